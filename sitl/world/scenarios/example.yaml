# A small hand-made scene: schema in sitl/world/spec.py. Lengths in metres, angles in degrees,
# positions in local NED (north, east); heights are above the local ground.
name: example
seed: 0
vehicle_radius_m: 0.35
bounds_ne_m: [[-5, -12], [45, 12]]
start: {north_m: 0, east_m: 0, yaw_deg: 0}
goal: {north_m: 40, east_m: 2}
terrain:
  resolution_m: 0.25
  margin_m: 12
  waves:
    - {amplitude_m: 0.4, wavelength_m: 30, direction_deg: 30, phase_deg: 0}
    - {amplitude_m: 0.1, wavelength_m: 8, direction_deg: 100, phase_deg: 45}
trees:
  - {north_m: 8, east_m: 1.5, radius_m: 0.25, height_m: 9, canopy_radius_m: 2.2, canopy_half_height_m: 2.5}
  - {north_m: 12, east_m: -2, radius_m: 0.3, height_m: 11, canopy_radius_m: 2.8, canopy_half_height_m: 3.0}
  - {north_m: 18, east_m: 3, radius_m: 0.18, height_m: 7, canopy_radius_m: 1.8, canopy_half_height_m: 2.0}
  - {north_m: 26, east_m: -1, radius_m: 0.22, height_m: 8}
rocks:
  - {north_m: 15, east_m: 0.5, radius_m: 0.6, height_m: 0.5}
  - {north_m: 31, east_m: 2.5, radius_m: 0.4, height_m: 0.3}
logs:
  - {from_ne_m: [21, -4], to_ne_m: [22, -0.5], radius_m: 0.25}
holes:
  - {north_m: 24, east_m: 3, radius_m: 0.8, depth_m: 0.6}
ditches:
  - {from_ne_m: [34, -8], to_ne_m: [34, 0], half_width_m: 0.6, depth_m: 0.5}
grass:
  - {north_m: 5, east_m: -4, radius_m: 2.5, height_m: 0.6}

"""Configuration of the point cloud, ground split, elevation map, traversability and costmap."""

from __future__ import annotations

from dataclasses import dataclass


MAX_MAP_CELLS = 4000  # a map side beyond this is a typo (16 M cells a layer), not a map


@dataclass
class MappingConfig:
    resolution_m: float = 0.2  # cell size [m]
    size_m: float = 40.0  # side of the rolling square map centred on the vehicle [m]
    # point cloud
    cloud_stride_px: int = 4  # keep every n-th pixel in rows and columns [px]
    max_range_m: float = 15.0  # depth beyond this is not mapped [m]
    max_point_sigma_m: float = 0.3  # points whose depth 1-sigma, projected on the horizontal or the vertical, exceeds this are not mapped: far, uncertain points land in the wrong cells and linger [m]
    attitude_sigma_rad: float = 0.005  # attitude 1-sigma behind each point's height sigma (times its range) [rad]
    min_range_m: float = 0.2  # depth nearer than this is not mapped (lens, own body) [m]
    # ground segmentation
    ground_slope_limit_deg: float = 35.0  # steepest ground the lowest-surface envelope follows [deg]
    obstacle_threshold_m: float = 0.12  # a point this far above the local ground is an obstacle [m]
    overhead_margin_m: float = 0.4  # rover: points this far above what it passes under are overhead (canopy) [m]
    ground_smoothing: bool = True  # 3x3 averaging of the ground estimate over observed cells
    # hidden ground (negative obstacles from missing observations)
    hidden_range_m: float = 10.0  # gaps in the observed ground are judged up to this range [m]
    hidden_min_gap_m: float = 0.5  # shortest unobserved gap in the ground that counts as hidden [m]
    hidden_spacing_factor: float = 3.0  # a gap must exceed this x the expected ground sample spacing
    # rover: the narrowest ditch it must be able to stop for; its speed is capped so that it can stop
    # within the range at which the hidden-ground rule flags one this wide (mapping.ground) [m]
    negative_obstacle_width_m: float = 0.8
    # the angle of a ditch's hidden gap that the depth's edge blur and the edge mask take away (the
    # lip's rows are smeared or masked), for the speed limit's range model; 0 = the geometry's gap.
    # `companion bench ditch` measured 5.6 deg on the depth emulator at 320x240 and 4.4 at 640x480;
    # 6 makes the range the speed limit assumes the range a ditch is seen at, and halves a rover's
    # speed (docs/perception.md) [deg]
    hidden_edge_loss_deg: float = 0.0
    # fusion and decay
    fusion_gate_sigma: float = 3.0  # a measurement this many sigma off the cell resets it [sigma]
    ground_view_tol_deg: float = 3.0  # rover: a cell's ground is fused from views no shallower than its steepest by more than this (mapping.elevation_map) [deg]
    top_lower_min_points: int = 8  # ground vehicles: a frame with fewer points in a cell lowers its top surface only weakly [-]
    top_lower_sparse_weight_inv: float = 10.0  # such a sparse, lower sample counts as 1/this of a measurement [-]
    min_height_var_m2: float = 0.0004  # floor of a measurement's height variance [m^2]
    decay_var_rate_m2_s: float = 0.002  # height variance added per second without observation [m^2/s]
    unknown_var_m2: float = 0.36  # a cell whose height variance exceeds this is unknown again [m^2]
    # traversability
    max_roughness_m: float = 0.08  # height std in a 3x3 window that counts as impassable (rover) [m]
    # an object standing on the ground (top minus ground) this tall is lethal for the rover, below its
    # step limit because the map reads small objects low: network depth blurs their tops into the
    # background and the slope-limited ground rises under them (a 0.20 m rock maps at 0.12-0.15 m
    # from 1-3 m with the depth emulator, which the 0.15 m step limit let the rover drive into) [m]
    max_obstacle_height_m: float = 0.10
    hidden_cost: float = 3.0  # extra cost of hidden ground that may be drivable (under a shallow ray, mapping.ground) [-]
    unknown_cost: float = 0.6  # extra cost of an unknown cell, relative to a free known cell [-]
    unknown_allowance_m: float = 0.8  # unknown cells this close to the vehicle cost nothing extra [m]
    copter_vertical_clearance_m: float = 0.8  # copter: obstacles above cruise height minus this block, and what hangs lower than cruise height + half its height + this [m]
    # costmap
    sigma_inflation_k: float = 1.0  # inflation grows by k x the obstacle's height 1-sigma [-]
    inflation_decay_m: float = 0.6  # soft cost beyond the lethal radius falls off over this [m]
    inflation_weight: float = 1.0  # peak of the soft inflation cost [-]

    @property
    def size_cells(self) -> int:
        """Map side in cells (even)."""
        n = int(round(self.size_m / self.resolution_m))
        return n + (n % 2)

    def validate(self) -> None:
        for name in ("resolution_m", "size_m", "max_range_m", "max_point_sigma_m", "obstacle_threshold_m",
                     "unknown_var_m2", "inflation_decay_m"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.negative_obstacle_width_m <= self.hidden_min_gap_m:
            raise ValueError(f"negative_obstacle_width_m ({self.negative_obstacle_width_m}) must exceed "
                             f"hidden_min_gap_m ({self.hidden_min_gap_m}): narrower gaps are never flagged")
        if self.cloud_stride_px < 1:
            raise ValueError(f"cloud_stride_px must be >= 1, got {self.cloud_stride_px}")
        if not 0.0 <= self.hidden_edge_loss_deg < 45.0:
            raise ValueError(f"hidden_edge_loss_deg must be in [0, 45), got {self.hidden_edge_loss_deg}")
        if not self.ground_view_tol_deg >= 0:
            raise ValueError(f"ground_view_tol_deg must be >= 0, got {self.ground_view_tol_deg}")
        if not 0 < self.ground_slope_limit_deg < 89:
            raise ValueError(f"ground_slope_limit_deg must be in (0, 89), got {self.ground_slope_limit_deg}")
        n_cells = self.size_m / self.resolution_m
        if not 10 <= n_cells <= MAX_MAP_CELLS:
            raise ValueError(f"size_m / resolution_m must give a map {10}-{MAX_MAP_CELLS} cells wide, got "
                             f"{self.size_m:g} m / {self.resolution_m:g} m = {n_cells:.3g}")

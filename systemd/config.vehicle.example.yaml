# Configuration of the companion daemon on a real vehicle: a rover whose autopilot (ArduPilot or
# PX4) is wired to the companion computer's UART, a USB (V4L2) or CSI (GStreamer) camera, and the
# depth network as an ONNX file. Copy to /etc/companion/config.yaml, set every key marked MUST for
# your vehicle, then run `companion preflight --config /etc/companion/config.yaml` before each flight.
#
# Only the keys a vehicle needs are here; every other key keeps its default (the whole list, with
# units: systemd/config.example.yaml, or `companion config --file THIS_FILE`). Unknown keys are
# rejected at start-up, naming the key. Units are in the key names (_m metres, _deg degrees,
# _s seconds, _hz hertz, _ms milliseconds, _mb megabytes).
#
# Frames: body FRD (x forward, y right, z down), origin where the daemon takes the vehicle to touch
# the ground (a rover's wheel contact under its centre): a camera 0.45 m above the ground has z -0.45.

vehicle:
  kind: rover                  # MUST: rover or copter (picks modes, limits and the hold action); preflight fails if the autopilot says otherwise
  footprint_radius_m: 0.35     # MUST: radius of a circle enclosing the vehicle [m]; obstacles are kept this far plus planning.clearance_m
  height_m: 0.6                # MUST: top of the vehicle above the ground [m]; a rover passes under nothing lower
  max_speed_m_s: 1.5           # cruise speed limit [m/s]
  max_accel_m_s2: 1.0          # braking deceleration the autopilot achieves [m/s^2] (ArduPilot rover: ATC_DECEL_MAX or ATC_ACCEL_MAX)
  turning_radius_m: 0.9        # minimum turning radius [m] (ArduPilot rover: TURN_RADIUS)
  cruise_height_m: 3.0         # copter only: flight height above the mapped ground [m]

mavlink:
  # MUST: the autopilot's port. A serial device with its baud rate (Jetson: /dev/ttyTHS1 is the
  # 40-pin header's UART; the autopilot's SERIALn_BAUD 921 and SERIALn_PROTOCOL 2, MAVLink 2), or
  # udpin:0.0.0.0:14550 / tcp:HOST:PORT behind a router such as mavlink-router
  connection: /dev/ttyTHS1,921600
  target_system: 0             # the autopilot's system id; 0 = the first autopilot HEARTBEAT heard
  imu_rate_hz: 200.0           # IMU stream requested [Hz]; the autopilot caps it at 0.8 x its loop rate (rover 50 Hz loop: 40 Hz)
  signing_key_hex: ''          # MAVLink 2 signing secret (64 hex digits) if the autopilot's port is signed
  record_tlog: /var/lib/companion/flight.tlog  # everything received, for `companion inspect` afterwards ('' = none)

camera:
  source: opencv               # MUST: opencv (V4L2 device, GStreamer pipeline, RTSP URL) or oak (OAK through depthai)
  # MUST: which camera. A V4L2 device (/dev/video0, or its index "0"), or a GStreamer pipeline
  # ending in appsink, e.g. a Jetson CSI camera:
  #   "nvarguscamerasrc sensor-id=0 ! video/x-raw(memory:NVMM),width=640,height=480,framerate=30/1 !
  #    nvvidconv ! video/x-raw,format=BGRx ! videoconvert ! video/x-raw,format=BGR ! appsink drop=true max-buffers=1"
  uri: /dev/video0
  calibration: /etc/companion/camera.yaml  # MUST: intrinsics written by `companion calibrate` (chessboard images of THIS camera at THIS resolution)
  width: 640                   # MUST: capture width [px], the calibration's
  height: 480                  # MUST: capture height [px], the calibration's
  fps: 15.0                    # capture rate [Hz]; preflight needs 0.8 x this (with 0: preflight.camera_min_fps)
  position_body_m: [0.20, 0.0, -0.45]  # MUST: the optical centre in body FRD [m] (x forward, y right, z down: -0.45 = 0.45 m above the ground)
  pitch_down_deg: 15.0         # MUST: the optical axis' tilt below the body's x axis [deg] (0 = level, positive = looking down)

depth:
  backend: onnx
  model_path: /var/lib/companion/models/dav2_small_308x406.onnx  # MUST: the exported network (companion/perception/EXPORT.md); empty = the shipped model, trained on simulated worlds only
  model:
    input_hw: [308, 406]       # the network input the file was exported for: height, width [px], multiples of 14
    providers: [TensorRT, CUDA, CPU]  # onnxruntime providers, tried in this order

preflight:
  depth_budget_ms: 150.0       # the network's median latency may not exceed this [ms]
  min_free_disk_mb: 2048.0     # free space where recordings go [MB]
  recording_dir: /var/lib/companion  # where recordings go ('' = the directory of mavlink.record_tlog)

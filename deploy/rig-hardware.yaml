# Sample configuration of a real rig (lightdome.models.rig_config.RigConfig; JSON Schema in schemas/).
# Copy it, measure your rig, and edit. Angles in degrees, lengths in mm.
#   angle = direction * (ticks - 2048) * 360 / 4096 + offset_deg
name: lab-dome-1
mode: hardware

serial:
  port: /dev/ttyDXL        # stable name from deploy/99-lightdome-dynamixel.rules (U2D2, latency 1 ms)
  baud: 1000000            # every servo must be set to this baud rate (Dynamixel Wizard)
  protocol: 2.0

axes:
  alpha:                   # platform, first Euler rotation about +Y
    id: 1
    offset_deg: 0.0        # axis angle when the servo sits at its centre tick 2048
    direction: 1
    min_deg: -180
    max_deg: 180
    profile_velocity: 120  # 0.229 rpm units
    profile_acceleration: 30
    tolerance_deg: 0.3
  beta:                    # platform tilt about +X; limited so the object cannot slide off
    id: 2
    offset_deg: 0.0
    direction: -1          # this servo is mounted mirrored
    min_deg: -60
    max_deg: 60
    profile_velocity: 80
    profile_acceleration: 20
    tolerance_deg: 0.3
  gamma:                   # platform, last rotation about +Y
    id: 3
    offset_deg: 0.0
    direction: 1
    min_deg: -180
    max_deg: 180
    profile_velocity: 120
    profile_acceleration: 30
    tolerance_deg: 0.3
  lambda:                  # lamp arm about world +Y; 0 = lamp beside the camera
    id: 4
    offset_deg: 90.0       # the arm points at 90° when the servo is centred
    direction: 1
    min_deg: 5             # the arm hits the camera mount below 5°
    max_deg: 170
    profile_velocity: 60
    profile_acceleration: 15
    tolerance_deg: 0.5

home: {alpha: 0.0, beta: 0.0, gamma: 0.0, lambda: 30.0}

camera_distance_mm: 600.0  # platform centre to the camera's centre of projection
lamp_distance_mm: 800.0    # platform centre to the lamp
lamp_intensity: 1.0
# the platform under the object (measure it once): processing ray casts it as an occluder and shadow caster,
# so what it hides of a base is filled instead of fitted to the disc's colour; leave it out if unknown
platform: {disc_radius_mm: 24.0, disc_thickness_mm: 4.0, post_radius_mm: 6.0, post_length_mm: 200.0, gap_mm: 0.0}

camera:
  kind: opencv
  device: /dev/video0      # index, device path or a GStreamer pipeline
  width: 1280
  height: 960
  fov_deg: 28.0            # horizontal; calibrate and replace with your intrinsics
  exposure_ms: 40.0

scanner:
  kind: none               # scan with your range scanner and hand the PLY to `lightdome process --scan`

time_scale: 1.0            # hardware runs in real time
move_timeout_margin_s: 3.0

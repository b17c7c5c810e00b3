id: afar_blocks_mavlink_bridge
label: AFAR MAVLink Bridge
category: '[AFAR]/MAVLink'
flags: [python]

parameters:
- id: connection
  label: Connection
  dtype: string
  default: udpin:127.0.0.1:14550
- id: source_system
  label: Our System ID
  dtype: int
  default: '255'
  category: Link
- id: source_component
  label: Our Component ID
  dtype: int
  default: '191'
  category: Link
- id: target_system
  label: Autopilot System ID (0 = any)
  dtype: int
  default: '0'
  category: Link
- id: target_component
  label: Autopilot Component ID
  dtype: int
  default: '1'
  category: Link
- id: baud
  label: Serial Baud
  dtype: int
  default: '57600'
  category: Link
- id: signing_key
  label: Signing Key
  dtype: string
  default: ''
  category: Link
- id: telemetry_hz
  label: Telemetry Rate (Hz)
  dtype: float
  default: '10.0'
- id: on_violation
  label: Outside Geofence
  dtype: enum
  default: '"clip"'
  options: ['"clip"', '"refuse"']
  option_labels: [Clip, Refuse]
- id: hold_mode
  label: Hold Mode
  dtype: enum
  default: '"loiter"'
  options: ['"loiter"', '"brake"']
  option_labels: [LOITER, BRAKE]
- id: lat_min
  label: Box Lat Min
  dtype: float
  default: '35.72688213193035'
  category: Geofence
- id: lat_max
  label: Box Lat Max
  dtype: float
  default: '35.72931030026633'
  category: Geofence
- id: lon_min
  label: Box Lon Min
  dtype: float
  default: '-78.69953825817279'
  category: Geofence
- id: lon_max
  label: Box Lon Max
  dtype: float
  default: '-78.69621514941473'
  category: Geofence
- id: margin_m
  label: Margin (m)
  dtype: float
  default: '5.0'
  category: Geofence
- id: alt_min_m
  label: Altitude Min (m)
  dtype: float
  default: '20.0'
  category: Geofence
- id: alt_max_m
  label: Altitude Max (m)
  dtype: float
  default: '100.0'
  category: Geofence
- id: speed_cap_mps
  label: Speed Cap (m/s)
  dtype: float
  default: '5.0'
  category: Geofence
- id: vehicle_safety
  label: Autopilot Fence/Failsafe
  dtype: enum
  default: '"off"'
  options: ['"off"', '"try"', '"require"']
  option_labels: [Leave alone, Set up if supported, Require]
  category: Geofence
- id: gcs_failsafe_s
  label: GCS Failsafe Timeout (s)
  dtype: float
  default: '5.0'
  category: Geofence
- id: heartbeat_timeout_s
  label: Link Timeout (s)
  dtype: float
  default: '3.0'
  category: Link
- id: command_timeout_s
  label: Command Timeout (s)
  dtype: float
  default: '1.5'
  category: Link
- id: command_tries
  label: Command Tries
  dtype: int
  default: '3'
  category: Link
- id: log_path
  label: Log File
  dtype: string
  default: ''
  category: Link
- id: clock
  label: Mission Clock (None = wall clock)
  dtype: raw
  default: None
  hide: part
  category: Link

inputs:
- domain: message
  id: target
  optional: true
- domain: message
  id: command
  optional: true

outputs:
- domain: message
  id: telemetry
  optional: true
- domain: message
  id: status
  optional: true

templates:
  imports: import afar_blocks
  make: |-
    afar_blocks.mavlink_bridge(connection=${connection}, source_system=${source_system}, source_component=${source_component}, target_system=${target_system}, target_component=${target_component}, telemetry_hz=${telemetry_hz}, lat_min=${lat_min}, lat_max=${lat_max}, lon_min=${lon_min}, lon_max=${lon_max}, margin_m=${margin_m}, alt_min_m=${alt_min_m}, alt_max_m=${alt_max_m}, speed_cap_mps=${speed_cap_mps}, on_violation=${on_violation}, hold_mode=${hold_mode}, signing_key=${signing_key}, heartbeat_timeout_s=${heartbeat_timeout_s}, command_timeout_s=${command_timeout_s}, command_tries=${command_tries}, baud=${baud}, log_path=${log_path}, clock=${clock}, vehicle_safety=${vehicle_safety}, gcs_failsafe_s=${gcs_failsafe_s})

documentation: |-
  MAVLink 2 bridge to an ArduPilot Copter in GUIDED mode (pymavlink, ardupilotmega dialect).

  Connection: tcp:HOST:PORT (SITL: tcp:127.0.0.1:5760), udpin:HOST:PORT, udpout:HOST:PORT, or a serial device /dev/ttyACM0:57600.

  In: target (lat, lon, alt_m, heading_deg, speed_mps, reason) -> SET_POSITION_TARGET_GLOBAL_INT (relative altitude, position and yaw) and MAV_CMD_DO_CHANGE_SPEED; command (action guided, arm, disarm, takeoff with alt_m, hold, rtl, land), each waiting for its COMMAND_ACK or the observed state, with retries.

  Out: telemetry (t, lat, lon, alt_m, heading_deg, vn/ve/vd_mps, armed, mode, gps_fix, ready, ...) on every GLOBAL_POSITION_INT; status (event link, command, target, ready, arm, safety, fence, gcs, speed, streams, gps, mode, statustext, error).

  Autopilot System ID 0 locks onto whichever autopilot answers on the link; while none does, the link status says what was heard.

  Arming waits until the vehicle is ready as a ground station judges it (GPS 3D fix, EKF_STATUS_REPORT absolute position, SYS_STATUS pre-arm bit), is sent once, and a refusal is retried with a back-off, with ArduPilot's PreArm texts in the status.

  Autopilot Fence/Failsafe (try/require): before take-off the box is uploaded as ArduPilot's inclusion polygon fence (FENCE_TYPE 5, FENCE_ALT_MAX at the altitude limit, FENCE_ACTION RTL, FENCE_ENABLE 1) and the GCS failsafe set (SYSID_MYGCS = our system id, FS_GCS_TIMEOUT, FS_GCS_ENABLE 1 = RTL), everything read back; take-off is refused if anything differs. A target the autopilot does not take (no POSITION_TARGET_GLOBAL_INT echo, no motion) is reported not_taken.

  Geofence: no target outside the box less the margin or outside the altitude limits is ever sent; it is clipped onto the allowed region or refused (Outside Geofence), and reported on status.

  Link loss: 3 s without an autopilot heartbeat is reported; targets are held (the latest is sent on reconnect) and streams re-requested.

file_format: 1

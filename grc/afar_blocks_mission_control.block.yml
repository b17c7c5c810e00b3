id: afar_blocks_mission_control
label: AFAR Mission Control
category: '[AFAR]/Mapping'
flags: [python]

parameters:
-   id: strategy
    label: Strategy
    dtype: enum
    default: '"default"'
    options: ['"default"', '"paper"', '"lawnmower"']
    option_labels: [Default (transmitter posterior, information planner), Paper (published GP and UCB), Lawnmower sweep + ML estimate]
-   id: config
    label: Config file (JSON/TOML)
    dtype: file_open
    default: ''
-   id: clock
    label: Mission clock
    dtype: raw
    default: None
    hide: part
-   id: tick_hz
    label: Tick rate (Hz)
    dtype: real
    default: '10.0'
-   id: log_path
    label: Mission log (JSON lines)
    dtype: file_save
    default: ''

inputs:
-   domain: message
    id: telemetry
-   domain: message
    id: sample
-   domain: message
    id: status
    optional: true

outputs:
-   domain: message
    id: command
    optional: true
-   domain: message
    id: target
    optional: true
-   domain: message
    id: control
    optional: true
-   domain: message
    id: estimate
    optional: true
-   domain: message
    id: map
    optional: true
-   domain: message
    id: status
    optional: true

templates:
    imports: import afar_blocks
    make: afar_blocks.mission_control(${strategy}, config=${config}, clock=${clock}, tick_hz=${tick_hz}, log_path=${log_path})

documentation: |-
    The whole mission: GUIDED, arm, take off to the search altitude, the search (legs from the strategy:
    fly to a target, hover for a sample or sample all along the way), the estimates at 180 s and 600 s after
    takeoff (mark "3min" / "10min", always given), then RTL.

    Inputs: telemetry and status from the AFAR MAVLink Bridge, samples from the AFAR Sample Filter.
    Outputs: command and target to the bridge (which applies the geofence), control to the sample filter
    (hover / continuous), estimate, map and status to monitors (AFAR ZMQ JSON Publisher) and logs.

    Config file: sections "mission", "strategy", "map", "planner" override any parameter. The mission clock
    is a WallClock for a real flight, the twin's SimClock in simulation (pass it from Python).

file_format: 1

id: afar_blocks_radio_mapper
label: AFAR Radio Mapper
category: '[AFAR]/Mapping'
flags: [python]

parameters:
-   id: preset
    label: Preset
    dtype: enum
    default: '"default"'
    options: ['"default"', '"paper"']
    option_labels: [Default (transmitter posterior, information planner), Paper (published GP and UCB)]
-   id: config
    label: Overrides (JSON)
    dtype: string
    default: ''
-   id: takeoff_t
    label: Takeoff time (s, NaN = detect)
    dtype: real
    default: float('nan')
-   id: plan
    label: Publish targets
    dtype: bool
    default: 'True'
    options: ['True', 'False']
-   id: arrive_m
    label: Arrival radius (m)
    dtype: real
    default: '5.0'
-   id: replan_s
    label: Replan period (s)
    dtype: real
    default: '10.0'

inputs:
-   domain: message
    id: sample
-   domain: message
    id: telemetry
    optional: true

outputs:
-   domain: message
    id: target
    optional: true
-   domain: message
    id: estimate
    optional: true
-   domain: message
    id: status
    optional: true

templates:
    imports: import afar_blocks
    make: afar_blocks.radio_mapper(${preset}, config=${config}, takeoff_t=${takeoff_t}, plan=${plan}, arrive_m=${arrive_m}, replan_s=${replan_s})

documentation: |-
    Builds the radio map from the samples, estimates where the transmitter is and picks the next waypoint.

    Default preset: the posterior of the transmitter position on a 2.5 m grid over the rover box (log-distance
    path loss with the AFAR antenna pattern, correlated shadowing, censored and saturated samples as bounds),
    updated online per sample; the planner flies where the next samples tell most about the transmitter per
    second of flight. Paper preset: the published GP (scikit-learn) with UCB waypoints and the auxiliary circle.

    Estimates: "live" after every sample, "3min" and "10min" at 180 s and 600 s after takeoff.
    Overrides: {"map": {...MapConfig fields}, "planner": {...PlannerConfig fields}}. Work runs in the block's own
    thread; the flowgraph never waits for it.

file_format: 1

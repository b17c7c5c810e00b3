id: afar_blocks_sample_filter
label: AFAR Sample Filter
category: '[AFAR]/Mapping'
flags: [python]

parameters:
-   id: preset
    label: Preset
    dtype: enum
    default: '"default"'
    options: ['"default"', '"paper"']
    option_labels: [Default (continuous, censored), Paper (hover, quality variance)]
-   id: config
    label: Overrides (JSON)
    dtype: string
    default: ''

inputs:
-   domain: message
    id: meas
-   domain: message
    id: telemetry
-   domain: message
    id: control
    optional: true

outputs:
-   domain: message
    id: sample

templates:
    imports: import afar_blocks
    make: afar_blocks.sample_filter(${preset}, config=${config})

documentation: |-
    Turns sounder readings (meas) and drone positions (telemetry) into radio-map samples. Each reading gets
    the drone position interpolated at its own time stamp; readings with NaN, without telemetry within 0.5 s on
    both sides, after a stream gap or below 10 m altitude are counted and not used.

    Default preset: continuous bins of 1 s or 5 m; readings that lost the pilot (quality < 60 dB and power
    within 15 dB of the noise floor, estimated on the fly) make censored samples (an upper bound); a sample at
    the strongest level seen is flagged saturated (a lower bound). Paper preset: a sample per hover (control
    port: {"mode": "hover", "duration_s": 6}), accepted when the quality variance is below 5 dB^2 (growing
    5 + 2^k until the first acceptance).

    Overrides: a JSON object of core.sample_filter.FilterConfig fields, e.g. {"bin_s": 2.0}.
    Every sample is emitted, accepted or not, with its reason. Runs in its own thread.

file_format: 1

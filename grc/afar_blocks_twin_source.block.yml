id: afar_blocks_twin_source
label: AFAR Digital Twin Source
category: '[AFAR]/Simulation'
flags: [ python ]

parameters:
-   id: rover_lat
    label: Rover Latitude (deg)
    dtype: real
    default: '35.72806709'
-   id: rover_lon
    label: Rover Longitude (deg)
    dtype: real
    default: '-78.69730398'
-   id: seed
    label: Seed
    dtype: int
    default: '0'
-   id: params
    label: Channel Parameters (JSON, empty = calibrated)
    dtype: file_open
    default: ''
-   id: channel
    label: Channel Model
    dtype: string
    default: 'afar'
-   id: max_speedup
    label: Max Speed-up (x real time, 0 = unthrottled)
    dtype: real
    default: '0'
-   id: sync_telemetry
    label: Wait for Telemetry
    dtype: bool
    default: 'True'
    options: ['True', 'False']
-   id: sync_timeout_s
    label: Telemetry Wait Timeout (s, wall)
    dtype: real
    default: '2.0'
    hide: part
-   id: telemetry_lag_s
    label: Telemetry May Trail By (s)
    dtype: real
    default: '0.25'
    hide: part
-   id: t0
    label: Start Time (s, mission clock)
    dtype: real
    default: '0'
    hide: part
-   id: link_db
    label: Link Budget (dB Ec/N0 at 1 m, None = drawn)
    dtype: raw
    default: None
    hide: part
-   id: power_offset_db
    label: Power Offset (dB, None = drawn)
    dtype: raw
    default: None
    hide: part
-   id: clock
    label: SimClock (None = own)
    dtype: raw
    default: None
    hide: part
-   id: chunk
    label: Max Samples per Call
    dtype: int
    default: '16384'
    hide: part
-   id: process
    label: Synthesize in a Child Process
    dtype: bool
    default: 'False'
    options: ['True', 'False']
    hide: part

inputs:
-   id: telemetry
    domain: message
    optional: true
-   id: control
    domain: message
    optional: true

outputs:
-   domain: stream
    dtype: complex

asserts:
- ${ max_speedup >= 0 }
- ${ chunk > 0 }

templates:
    imports: import afar_blocks
    make: afar_blocks.twin_source(rover_lat=${rover_lat}, rover_lon=${rover_lon}, seed=${seed}, params=${params},
        clock=${clock}, t0=${t0}, max_speedup=${max_speedup}, sync_telemetry=${sync_telemetry},
        sync_timeout_s=${sync_timeout_s}, telemetry_lag_s=${telemetry_lag_s}, link_db=${link_db},
        power_offset_db=${power_offset_db}, chunk=${chunk}, channel=${channel},
        process=${process})

documentation: |-
    The IQ-level digital twin: the AFAR pilot (2 Msps, 3.24 GHz) as the drone's B210 would receive it from a
    rover at the given position, through the channel calibrated on the real AFAR flights (path loss, antenna
    null overhead, ground reflection, correlated shadowing with line-of-sight blockage, fading, heading, thermal
    noise, interference spells, I/Q clipping, per-flight power offset, +-2 ppm carrier and sample-clock offset).

    The drone's position comes from telemetry messages (t, lat, lon, alt_m, heading_deg, vn/ve/vd_mps;
    interpolated, extrapolated 1 s with the velocity, then held). An rx_time tag (mission clock) marks the
    first sample and the first after each gap.

    Master of simulated time: it advances its SimClock (Clock, or its own) by the duration of what it emits;
    with Wait for Telemetry it waits (up to the timeout, wall time) until telemetry has caught up with its
    time, so that a vehicle emulator on the same clock stays in step. Max Speed-up throttles it.

    Channel Model: afar (the calibrated channel above), free-space-clipping (AERPAW's emulator: free space and a
    clipping receiver), two-ray (direct and ground-reflected rays, antenna pattern, log-normal shadowing), field
    (a gridded map from a file, or a set of maps: one per flight, by its seed), or module:Class of your own (see
    sim/channels in the README).

    Synthesize in a Child Process: the same samples, made in a process of its own (it ends with the
    flowgraph's process), so that the synthesis does not share the GIL with the flowgraph's Python blocks: the
    simulated mission runs faster (afar_sim --iq does so).

    Fault hooks (control port, PMT dicts): {fault: interference, start_s, duration_s, inr_db} adds white
    interference inr_db above the noise; {fault: gap, t_s, n_samples} drops samples (the clock moves on).

file_format: 1

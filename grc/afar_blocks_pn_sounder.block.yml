id: afar_blocks_pn_sounder
label: AFAR PN Sounder
category: '[AFAR]/Sounder'
flags: [ python ]

parameters:
-   id: samp_rate
    label: Sample Rate
    dtype: real
    default: samp_rate
-   id: rx_gain_db
    label: RX Gain (dB, subtracted from power)
    dtype: real
    default: '0'
-   id: start_time
    label: Start Time (s, without rx_time tags)
    dtype: real
    default: '0'
-   id: max_cfo_hz
    label: Max Carrier Offset (Hz)
    dtype: real
    default: '12e3'
-   id: degree
    label: LFSR Degree
    dtype: int
    default: '12'
    hide: part
-   id: mask
    label: LFSR Mask (0 = default)
    dtype: int
    default: '0'
    hide: part
-   id: seed
    label: LFSR Seed
    dtype: int
    default: '1'
    hide: part
-   id: samples_per_chip
    label: Samples per Chip
    dtype: int
    default: '16'
-   id: rolloff
    label: RRC Rolloff
    dtype: real
    default: '0.99'
    hide: part
-   id: ntaps
    label: RRC Taps
    dtype: int
    default: '161'
    hide: part
-   id: max_bad_fraction
    label: Max NaN/inf Fraction per Period
    dtype: real
    default: '0.01'
    hide: part
-   id: detect_threshold_db
    label: Detection Threshold (dB, post-correlation)
    dtype: real
    default: '10'
    hide: part

inputs:
-   domain: stream
    dtype: complex

outputs:
-   label: power_db
    domain: stream
    dtype: float
-   label: quality_db
    domain: stream
    dtype: float
-   id: meas
    domain: message
    optional: true

asserts:
- ${ samp_rate > 0 }
- ${ 0 <= max_cfo_hz < samp_rate / 4 }
- ${ 2 <= samples_per_chip }
- ${ 0 <= max_bad_fraction < 0.5 }

templates:
    imports: import afar_blocks
    make: afar_blocks.pn_sounder(samp_rate=${samp_rate}, rx_gain_db=${rx_gain_db}, start_time=${start_time},
        max_cfo_hz=${max_cfo_hz}, degree=${degree}, mask=${mask}, seed=${seed}, samples_per_chip=${samples_per_chip},
        rolloff=${rolloff}, ntaps=${ntaps}, max_bad_fraction=${max_bad_fraction},
        detect_threshold_db=${detect_threshold_db})
    callbacks:
    - set_rx_gain_db(${rx_gain_db})

documentation: |-
    The PN channel sounder: one reading per PN period (chips x samples per chip samples; 32.76 ms for AFAR).

    Outputs: power_db and quality_db, one item per period, with AERPAW's definitions (correlation at 1 sample
    per chip, peak rolled to index 2: power = 20log10|c1+c2+c3| - rx_gain_db; quality = that - 20log10|mean(c[2000:3000])|;
    ~72.2 dB on a clean pilot, ~44 dB on noise). The meas message port carries a dict per reading:
    t, power_db, quality_db, snr_db (Ec/N0), rss_dbfs (pilot power alone), cfo_hz, delay_samples (code phase);
    the last four are NaN when the pilot is not detected in that period.

    No loop to tune: acquires over +-Max Carrier Offset at any code phase, tracks carrier and sample-clock drift.
    t is the middle of the period, from UHD rx_time tags when present, else Start Time + samples / Sample Rate.
    A period with more than the max fraction of NaN/inf samples gives NaN on both outputs and no meas message.

file_format: 1

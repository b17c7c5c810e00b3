id: afar_blocks_sigmf_source
label: AFAR SigMF Source
category: '[AFAR]/Sources'
flags: [ python ]

parameters:
-   id: filename
    label: Recording (.sigmf-meta)
    dtype: file_open
    default: ''
-   id: repeat
    label: Repeat
    dtype: bool
    default: 'False'
    options: ['True', 'False']
    option_labels: ['Yes', 'No']

outputs:
-   domain: stream
    dtype: complex

templates:
    imports: import afar_blocks
    make: afar_blocks.sigmf_source(${filename}, repeat=${repeat})

documentation: |-
    Replays a SigMF recording (cf32_le or ci16_le, one channel) as a complex stream. The file is validated when
    the flowgraph starts: a missing, truncated or inconsistent recording or an unsupported datatype stops it with
    an error naming the file and the problem.

    Tags, as gr-uhd's USRP source emits them: rx_rate and rx_freq (from the metadata) on the first sample, and
    rx_time (uint64 seconds, double fraction) from each capture's core:datetime at its first sample, so that the
    readings of a replayed recording carry the recording's own times. The rate is not a parameter: use the one the
    metadata gives in the blocks downstream.

file_format: 1

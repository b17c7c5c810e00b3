id: afar_blocks_zmq_publisher
label: AFAR ZMQ JSON Publisher
category: '[AFAR]/Monitoring'
flags: [python]

parameters:
-   id: endpoint
    label: Endpoint
    dtype: string
    default: tcp://127.0.0.1:5556
-   id: allow_remote
    label: Allow non-loopback
    dtype: bool
    default: 'False'
    options: ['True', 'False']

inputs:
-   domain: message
    id: status
    optional: true
-   domain: message
    id: sample
    optional: true
-   domain: message
    id: estimate
    optional: true
-   domain: message
    id: map
    optional: true
-   domain: message
    id: telemetry
    optional: true
-   domain: message
    id: target
    optional: true

templates:
    imports: import afar_blocks
    make: afar_blocks.zmq_publisher(${endpoint}, allow_remote=${allow_remote})

documentation: |-
    Publishes every message it receives as JSON on a ZMQ PUB socket: two frames, the topic (the input port's
    name) and the JSON text of the PMT dict. Binds to loopback unless "Allow non-loopback" is set.
    Subscribe with afar_monitor, or any ZMQ SUB socket. Sending never blocks the flowgraph.

file_format: 1

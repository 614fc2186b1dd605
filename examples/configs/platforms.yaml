# Several platforms on one bus: a fleet manager, a dashboard and a WMS.
#   fleetmesh run examples/configs/platforms.yaml
# Secrets come from the environment: FM_TOKEN, WMS_TOKEN, ERP_TOKEN (and WMS_MQTT_PASSWORD when the broker wants one).
# Every platform that may command has a token_env: without one any peer could send its id (a load error).
gateway:
  id: site-a

bus:
  mode: peer
  listen: [tcp/127.0.0.1:7447]
  history: 16                    # samples per key kept for advanced subscribers to recover

connectors:
  - {type: sim, fleet: mir, robots: 3, rate: 2}
  - {type: sim, name: agv, fleet: agv, prefix: agv-, robots: 2, rate: 2}

platforms:
  # Reads everything on the bus, commands every robot (its commands carry FM_TOKEN).
  - id: fleet-manager
    token_env: FM_TOKEN
    read: ["**"]
    command: ["**"]

  # Reads, never commands.
  - id: dashboard
    read: ["**"]
    command: []

  # Sees and pauses the mir fleet only, in VDA 5050 over its own MQTT broker.
  - id: wms
    token_env: WMS_TOKEN
    read: ["mir/*"]
    command: ["mir/*"]
    actions: [pause, resume, cancel]
    egress:
      type: mqtt
      url: mqtt://127.0.0.1:1883
      format: vda5050            # uagv/v2/<fleet>/<robot>/state, .../connection; instantActions and order in
      streams: [state, presence]
      qos: 1
      reply_topic: wms/replies
      buffer:
        path: fleetmesh-buffer/site-a-wms.sqlite
        max_rows: 200000
        max_bytes: 134217728     # 128 MiB
        overflow: drop_oldest

  # An ERP that wants batches over HTTP and sends commands to our endpoint.
  - id: erp
    token_env: ERP_TOKEN         # on the bus and as the webhook's Bearer token
    read: ["agv/*"]
    command: ["agv/*"]
    egress:
      type: webhook
      url: http://127.0.0.1:9000/fleetmesh
      listen: 127.0.0.1:9001     # POST /commands
      streams: [state]

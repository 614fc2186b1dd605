# VDA 5050 v2 AGVs on an MQTT broker, through the built-in profile.
#   uv run python -m fleetmesh.connectors.mqtt.broker --port 1883
#   uv run python examples/robots/vda5050_agv.py --broker mqtt://127.0.0.1:1883 --count 3
#   uv run fleetmesh run examples/configs/vda5050.yaml
#   uv run fleetmesh send agv/agv-1 move_to x=3 y=2
gateway:
  id: vda-gateway
bus:
  mode: peer
  listen: [tcp/127.0.0.1:7447]
connectors:
  - type: mqtt
    name: vda
    fleet: agv
    vendor: acme
    broker: mqtt://127.0.0.1:1883
    # username: ${MQTT_USER}
    # password: ${MQTT_PASSWORD}
    profile: vda5050
    vda5050:
      interface_name: uagv
      manufacturer: acme
      serials: []            # empty: every AGV seen on uagv/v2/acme/+/...
      version: "2.0.0"       # or "2.1.0": written into every header we send
      release_ahead: 3       # nodes released ahead of the AGV; the rest goes as horizon, released by order updates
      wait_for_completion: true
      timeout: 120
    # the AGVs' own maps (vda5050_agv.py --map-robots 1): one retained JSON message per map on
    # uagv/v2/acme/<serial>/map, published as agv/<serial>/map, in the AGV's own frame
    map:
      topic: uagv/v2/acme/+/map
      robot_id: {topic_level: 3}
      fields:
        map_id: mapId
        stamp: {path: mapVersion, optional: true}   # a repeated version is not decoded again
        data: map                                    # base64 PNG (vda5050_agv.py --map-format cells: 'cells')
        resolution: resolution
        origin.x: origin.x
        origin.y: origin.y
        origin.theta: {path: origin.theta, default: 0.0}
        width: {path: width, optional: true}
        height: {path: height, optional: true}
# Mapping of every topic and field: docs/vda5050.md

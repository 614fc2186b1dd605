# The demo's gateway (fleetmesh demo): one robot fleet of every protocol, reusing the example
# configs' blocks. The demo sets the *_PORT, *_PASSWORD and MQTT_URL variables.
gateway:
  id: demo
  command_timeout: 20
  sites: [site]          # a move_to in frame "site" goes to the robot in its own frame
bus:
  mode: peer
  listen: [tcp/127.0.0.1:7447]
connectors:
  - <<: !include mir.yaml#/connectors/0          # REST: MiR-like robots (mir-1, mir-2 serve their maps)
    fleet: mir
  - <<: !include vda5050.yaml#/connectors/0      # MQTT: VDA 5050 AGVs (agv-1 publishes its map)
    fleet: vda
    broker: ${MQTT_URL}
  - <<: !include air_sensor.yaml#/connectors/0   # MQTT: air-quality sensor
    fleet: sensors
    broker: ${MQTT_URL}
  - <<: !include arcl.yaml#/connectors/0         # TCP: ARCL robot
    fleet: arcl
  - <<: !include modbus_agv.yaml#/connectors/0   # Modbus TCP AGVs
    fleet: modbus
services:
  - type: site           # the robots' own maps registered into one site frame: site poses, site commands
    site: site
    debounce: 1.0
  - type: mapmerge
    continuous: true
    debounce: 1.0

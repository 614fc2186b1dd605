# The gateway of packaging/compose.yaml: client of the router, air sensors on the broker, a few
# simulated robots, a fleet manager that may command them, metrics and health on 0.0.0.0:9464
# (published on the host's loopback only by compose).
gateway:
  id: site-a
  log_format: json
bus:
  mode: client
  listen: []
  connect: [tcp/zenohd:7447]
metrics:
  listen: 0.0.0.0:9464
connectors:
  - type: sim
    name: sim
    fleet: demo
    robots: 10
    rate: 2
  - type: mqtt
    name: air
    fleet: sensors
    broker: mqtt://mosquitto:1883
    subscriptions:
      - topic: site/+/air/+/reading
        robot_id: {topic_level: 3}
        qos: 1
        telemetry:
          air:
            pm2_5: {path: pm.pm2_5, symbol: ug/m3}
            pm10: {path: pm.pm10, symbol: ug/m3}
            co2: {path: co2_ppm, symbol: ppm}
            temperature: {path: temp_c, symbol: degC}
            humidity: {path: rh_pct, symbol: "%"}
            voc: {path: voc_ppb, symbol: ppb}
platforms:
  - id: fleet-manager
    token_env: FM_TOKEN
    read: ["**"]
    command: ["demo/*"]
    egress:
      type: mqtt
      url: mqtt://mosquitto:1883
      qos: 1
      buffer: {path: /var/lib/fleetmesh/fleet-manager.sqlite}

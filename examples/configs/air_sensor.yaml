# Air-quality sensors (examples/robots/air_sensor.py) on an MQTT broker: JSON and a regex-matched text line.
#   uv run python examples/robots/air_sensor.py --broker mqtt://127.0.0.1:1883 --count 2
#   uv run fleetmesh run examples/configs/air_sensor.yaml
gateway:
  id: air-gateway
bus:
  mode: peer
  listen: [tcp/127.0.0.1:7447]
connectors:
  - type: mqtt
    name: air
    fleet: sensors
    broker: mqtt://127.0.0.1:1883
    subscriptions:
      - topic: site/+/air/+/reading          # JSON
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
      - topic: legacy/air/+                  # text, one line of key=value pairs
        format: text
        pattern: 'id=(?P<id>[\w.-]+);pm25=(?P<pm25>[\d.]+);pm10=(?P<pm10>[\d.]+);co2=(?P<co2>\d+);t=(?P<t>-?[\d.]+);rh=(?P<rh>[\d.]+);voc=(?P<voc>\d+)'
        robot_id: {path: id}                 # from a named group
        telemetry:
          air_legacy:
            pm2_5: {path: pm25, type: float, symbol: ug/m3}
            co2: {path: co2, type: int, symbol: ppm}
            temperature: {path: t, type: float, symbol: degC}
      - topic: site/+/air/+/status           # retained online / last will offline
        format: text
        robot_id: {topic_level: 3}
        presence: {path: value}
    commands:
      calibrate:
        topic: site/wh1/air/${robot_id}/cmd
        payload: {id: "${id}", op: calibrate}
        reply:
          topic: site/wh1/air/${robot_id}/cmd/reply
          correlation: {path: id}
          status: {path: result, map: {ok: succeeded, error: failed}}
          message: {path: message, optional: true}
          timeout: 5
      set_rate:
        topic: site/wh1/air/${robot_id}/cmd
        payload: {id: "${id}", op: set_rate, rate: "${rate}"}
        reply:
          topic: site/wh1/air/${robot_id}/cmd/reply
          status: {path: result, map: {ok: succeeded, error: failed}}
          message: {path: message, optional: true}

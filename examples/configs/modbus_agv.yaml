# Three simulated AGV-X robots over Modbus TCP. Start the simulator first:
#   uv run python examples/robots/modbus_agv.py --port 5020 --units 3
# then: uv run fleetmesh run examples/configs/modbus_agv.yaml
#       uv run fleetmesh send agv/agv-1 move_to x=2.0 y=1.5 theta=1.57
gateway:
  id: modbus-gateway
bus:
  mode: peer
  listen: [tcp/127.0.0.1:7447]
connectors:
  - type: modbus
    name: agvs
    fleet: agv
    vendor: Acme
    model: AGV-X
    period: 0.2
    timeout: 1.0
    offline_after: 3
    backoff: {initial: 0.5, maximum: 10}
    profiles:
      # one file per robot model, relative to this config file
      agv-x: profiles/agv-x.yaml
    devices:
      - {id: agv-1, host: 127.0.0.1, port: "${MODBUS_PORT:-5020}", unit: 1, profile: agv-x}
      - {id: agv-2, host: 127.0.0.1, port: "${MODBUS_PORT:-5020}", unit: 2, profile: agv-x}
      - {id: agv-3, host: 127.0.0.1, port: "${MODBUS_PORT:-5020}", unit: 3, profile: agv-x}

# A gateway with the built-in simulated robots: no external robot needed.
gateway:
  id: sim-gateway
bus:
  mode: peer
  listen: [tcp/127.0.0.1:7447]
connectors:
  - type: sim
    name: sim
    fleet: sim
    robots: 5
    rate: 2

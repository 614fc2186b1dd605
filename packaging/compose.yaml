# A site on one host: a Zenoh router, an MQTT broker and a gateway (the example config in compose/).
#   docker compose -f packaging/compose.yaml up --build
#   curl -s 127.0.0.1:9464/readyz ; curl -s 127.0.0.1:9464/metrics | grep fleetmesh_connector_robots
#   docker compose -f packaging/compose.yaml exec mosquitto \
#     mosquitto_pub -t site/wh1/air/aq-1/reading -m '{"pm": {"pm2_5": 4.1, "pm10": 9}, "co2_ppm": 640, "temp_c": 21.5, "rh_pct": 40, "voc_ppb": 80}'
# Platforms connect to the router (tcp/<host>:7447) and see the gateway's robots.
name: fleetmesh

services:
  zenohd:
    # the router's 1.x version should match the eclipse-zenoh the gateway is built with (1.10)
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    command: ["-c", "/etc/zenohd/router.json5"]
    volumes:
      - ./compose/zenohd.json5:/etc/zenohd/router.json5:ro
    ports:
      - "7447:7447"
    restart: unless-stopped

  mosquitto:
    image: eclipse-mosquitto:2
    volumes:
      - ./compose/mosquitto.conf:/mosquitto/config/mosquitto.conf:ro
    ports:
      - "127.0.0.1:1883:1883"
    restart: unless-stopped

  gateway:
    build:
      context: ..
      dockerfile: packaging/Dockerfile
      args:
        PLUGINS: "mqtt rest"
    image: fleetmesh:local
    command: ["run", "/etc/fleetmesh/gateway.yaml", "--log-format", "json"]
    depends_on: [zenohd, mosquitto]
    environment:
      FM_TOKEN: ${FM_TOKEN:?set FM_TOKEN, the fleet manager's command secret}
    volumes:
      - ./compose/gateway.yaml:/etc/fleetmesh/gateway.yaml:ro
      - buffers:/var/lib/fleetmesh
    ports:
      - "127.0.0.1:9464:9464"
    read_only: true
    tmpfs: [/tmp]
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    ulimits:
      nofile: {soft: 65536, hard: 65536}
    healthcheck:
      test: ["CMD", "python", "-c",
             "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:9464/healthz', timeout=3).status != 200)"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 10s
    restart: unless-stopped

volumes:
  buffers: {}

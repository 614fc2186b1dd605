# A gateway that is also the site's Zenoh router, with user/password authentication and access control.
#   FLEETMESH_ROUTER_PASSWORD=... FLEETMESH_USERS_FILE=/etc/fleetmesh/users.txt FM_TOKEN=... \
#     fleetmesh run examples/configs/secure.yaml
# users.txt has one "user:password" per line (see docs/security.md); platforms connect in client mode with
#   transport.auth.usrpwd {user, password}. No credentials, or wrong ones: the session is refused.
gateway:
  id: secure-site

bus:
  mode: router
  listen: [tcp/127.0.0.1:7447]   # add TLS in production: tls/0.0.0.0:7447 and transport.link.tls (docs/security.md)
  zenoh:
    transport:
      auth:
        usrpwd:
          user: gateway
          password: ${FLEETMESH_ROUTER_PASSWORD}
          dictionary_file: ${FLEETMESH_USERS_FILE}
    access_control:
      enabled: true
      default_permission: allow
      rules:
        # Commands are queries on the cmd keys: the router drops the dashboard's before any gateway sees them.
        - id: no-commands
          permission: deny
          flows: [ingress]
          messages: [query, put, delete]
          key_exprs: ["fleetmesh/robot/*/*/cmd"]
        # And it may not read the fleet it has no business reading. A rule on what it asks for
        # (ingress: subscriptions, queries) misses a wider key such as fleetmesh/robot/**; one on what the
        # router hands it (egress: samples, replies, tokens, whose keys are concrete) does not.
        - id: not-fleet-mir
          permission: deny
          flows: [ingress]
          messages: [declare_subscriber, query, declare_liveliness_subscriber, liveliness_query]
          key_exprs: ["fleetmesh/robot/mir/**"]
        - id: no-samples-of-fleet-mir
          permission: deny
          flows: [egress]
          messages: [put, delete, reply, liveliness_token]
          key_exprs: ["fleetmesh/robot/mir/**"]
        # Only gateways publish: robot data, maps and site registrations (which turn every site command into
        # the robot's frame) come from them. A platform or a dashboard publishing a forged registration or
        # map would steer robots past the platform permissions; a put on a wider key ("fleetmesh/**") is
        # included in "**", so it is refused too.
        - id: no-publishing
          permission: deny
          flows: [ingress]
          messages: [put, delete]
          key_exprs: ["**"]
      subjects:
        - id: dashboards
          usernames: [dash]
        - id: platforms
          usernames: [fm]
      policies:
        - rules: [no-commands, not-fleet-mir, no-samples-of-fleet-mir]
          subjects: [dashboards]
        - rules: [no-publishing]
          subjects: [dashboards, platforms]

connectors:
  - {type: sim, name: sim, fleet: sim, robots: 2, rate: 5}

platforms:
  - id: fm
    token_env: FM_TOKEN          # its commands carry this secret: no other peer can claim to be fm
    command: ["**"]
  - id: dash
    read: ["sim/*"]

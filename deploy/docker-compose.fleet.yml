# A fleet: two drones, each with its own router and SLAM, meshing to one ground router, and two
# replicas each of the mapper and the planner sharing the drones (--fleet.shard). See deploy/README.md
# ("Fleet") and docs/SCALING.md.
#
#   docker build -f deploy/Dockerfile -t vgfnav:latest .
#   docker compose -f deploy/docker-compose.fleet.yml --profile fleet up -d          # all on one host
#   docker compose -f deploy/docker-compose.fleet.yml --profile fleet-ground up -d   # ground station only
#   docker compose -f deploy/docker-compose.fleet.yml --profile fleet-d1 up -d       # on drone d1 only
#
# A file of its own, not a profile of docker-compose.yml: its ground router keeps the service name
# "ground" that deploy/zenoh/drone.json5 connects to, its project ("vgf-fleet": network, volume) is
# apart from the single-drone stack's, and an unsharded mapper or planner of that file (which serves
# every drone) can never run beside the sharded replicas.
#
# Each SLAM command is exactly what `vgf up --config deploy/vgf.toml` runs for its drone; each replica's
# is what it runs for the mapper / planner with the replica's own --runtime.instance plus --fleet.shard
# (the planners with a goals folder of their own, the mappers with a pin). tests/deploy/
# test_compose_fleet.py checks it.
# The drone routers connect to the ground router by its service name: on separate machines, make
# "ground" resolve to the ground station (or set GROUND in deploy/zenoh/drone.json5).

name: vgf-fleet

services:
  ground:
    image: vgfnav:latest
    profiles: ["fleet", "fleet-ground"]
    command: ["vgf", "router", "--zenoh-config", "/etc/vgf/zenoh/ground.json5"]
    ports: ["7447:7447"]
    restart: unless-stopped

  drone1:
    image: vgfnav:latest
    profiles: ["fleet", "fleet-d1"]
    command: ["vgf", "router", "--zenoh-config", "/etc/vgf/zenoh/drone.json5", "--listen", "tcp/0.0.0.0:7447"]
    restart: unless-stopped

  slam-d1:
    image: vgfnav:latest
    profiles: ["fleet", "fleet-d1"]
    depends_on: ["drone1"]
    command: ["vgf", "slam", "--runtime.mode", "client", "--runtime.connect", "tcp/drone1:7447", "--runtime.instance", "slam-d1", "--runtime.drone-id", "d1"]
    restart: unless-stopped

  drone2:
    image: vgfnav:latest
    profiles: ["fleet", "fleet-d2"]
    command: ["vgf", "router", "--zenoh-config", "/etc/vgf/zenoh/drone.json5", "--listen", "tcp/0.0.0.0:7447"]
    restart: unless-stopped

  slam-d2:
    image: vgfnav:latest
    profiles: ["fleet", "fleet-d2"]
    depends_on: ["drone2"]
    command: ["vgf", "slam", "--runtime.mode", "client", "--runtime.connect", "tcp/drone2:7447", "--runtime.instance", "slam-d2", "--runtime.drone-id", "d2"]
    restart: unless-stopped

  # Mapper replicas share one state folder: each drone's map is runs/state/mapper/<drone>.npz, written
  # (atomically) only by its owner, so a new owner loads the map of a drone whose owner died.
  # The hash alone gives both d1 and d2 to mapper-b: the pin (the same on every replica) gives d1 to
  # mapper-a while it lives.
  mapper-a:
    image: vgfnav:latest
    profiles: ["fleet", "fleet-ground"]
    depends_on: ["ground"]
    command: ["vgf", "mapper", "--runtime.mode", "client", "--runtime.connect", "tcp/ground:7447", "--runtime.instance", "mapper-a", "--state-dir", "runs/state/mapper", "--model", "models/vgfnet_lite.onnx", "--fleet.shard", "--fleet.assign", "d1=mapper-a"]
    volumes: ["state:/opt/vgf/runs/state"]
    restart: unless-stopped

  mapper-b:
    image: vgfnav:latest
    profiles: ["fleet", "fleet-ground"]
    depends_on: ["ground"]
    command: ["vgf", "mapper", "--runtime.mode", "client", "--runtime.connect", "tcp/ground:7447", "--runtime.instance", "mapper-b", "--state-dir", "runs/state/mapper", "--model", "models/vgfnet_lite.onnx", "--fleet.shard", "--fleet.assign", "d1=mapper-a"]
    volumes: ["state:/opt/vgf/runs/state"]
    restart: unless-stopped

  # Planner replicas never share a goals folder (a planner writes one goals.json per folder): each has
  # its own, runs/state/<instance>.
  planner-a:
    image: vgfnav:latest
    profiles: ["fleet", "fleet-ground"]
    depends_on: ["ground"]
    command: ["vgf", "planner", "--runtime.mode", "client", "--runtime.connect", "tcp/ground:7447", "--runtime.instance", "planner-a", "--state-dir", "runs/state/planner-a", "--fleet.shard"]
    volumes: ["state:/opt/vgf/runs/state"]
    restart: unless-stopped

  planner-b:
    image: vgfnav:latest
    profiles: ["fleet", "fleet-ground"]
    depends_on: ["ground"]
    command: ["vgf", "planner", "--runtime.mode", "client", "--runtime.connect", "tcp/ground:7447", "--runtime.instance", "planner-b", "--state-dir", "runs/state/planner-b", "--fleet.shard"]
    volumes: ["state:/opt/vgf/runs/state"]
    restart: unless-stopped

volumes:
  state: {}

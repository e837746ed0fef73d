# The VGF-Net navigation stack in containers: a Zenoh router and the three services.
#
#   docker build -f deploy/Dockerfile -t vgfnav:latest .
#   docker compose -f deploy/docker-compose.yml --profile ground up -d   # ground station: router, mapper, planner
#   docker compose -f deploy/docker-compose.yml --profile drone up -d    # on the drone: router, SLAM
#   docker compose -f deploy/docker-compose.yml --profile ground --profile drone up   # all on one host
#
# The drone router (deploy/zenoh/drone.json5) connects to the ground router at host "ground"; on two
# machines set GROUND in deploy/zenoh/drone.json5 (or override the router's --connect) to the ground
# station's address. Each service command below is exactly what `vgf up --config deploy/vgf.toml`
# runs (tests/deploy/test_compose.py checks it), with the router endpoint of this network.
# For TLS + user/password + access control use deploy/zenoh/secure/ (see deploy/README.md).
# Several drones with mapper and planner replicas sharing them: deploy/docker-compose.fleet.yml.

services:
  ground:
    image: vgfnav:latest
    profiles: ["ground"]
    command: ["vgf", "router", "--zenoh-config", "/etc/vgf/zenoh/ground.json5"]
    ports: ["7447:7447"]
    restart: unless-stopped

  mapper:
    image: vgfnav:latest
    profiles: ["ground"]
    depends_on: ["ground"]
    command: ["vgf", "mapper", "--runtime.mode", "client", "--runtime.connect", "tcp/ground:7447", "--runtime.instance", "mapper", "--state-dir", "runs/state/mapper", "--model", "models/vgfnet_lite.onnx"]
    volumes: ["state:/opt/vgf/runs/state"]
    restart: unless-stopped

  planner:
    image: vgfnav:latest
    profiles: ["ground"]
    depends_on: ["ground"]
    command: ["vgf", "planner", "--runtime.mode", "client", "--runtime.connect", "tcp/ground:7447", "--runtime.instance", "planner", "--state-dir", "runs/state/planner"]
    volumes: ["state:/opt/vgf/runs/state"]
    restart: unless-stopped

  drone:
    image: vgfnav:latest
    profiles: ["drone"]
    command: ["vgf", "router", "--zenoh-config", "/etc/vgf/zenoh/drone.json5", "--listen", "tcp/0.0.0.0:7447"]
    restart: unless-stopped

  slam:
    image: vgfnav:latest
    profiles: ["drone"]
    depends_on: ["drone"]
    command: ["vgf", "slam", "--runtime.mode", "client", "--runtime.connect", "tcp/drone:7447", "--runtime.instance", "slam-d1", "--runtime.drone-id", "d1"]
    restart: unless-stopped

volumes:
  state: {}

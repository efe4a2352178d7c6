# A Zenoh router, one policy server and one sim client, all in client mode through the router.
#   docker compose -f docker/compose.yaml up --build      (the bundled checkpoint; CKPT=path/to/ckpt for another)
# Scale the servers with `--scale server=2`: replicas share the key, clients fail over between them.
services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports: ["7447:7447"]
  server:
    build: { context: .., dockerfile: docker/Dockerfile.server }
    command: ["--ckpt", "/ckpt", "--mode", "client", "--connect", "tcp/router:7447"]
    volumes: ["${CKPT:-../checkpoints/dexart-bucket-small}:/ckpt:ro"]
    depends_on: [router]
  client:
    build: { context: .., dockerfile: docker/Dockerfile.client, args: { EXTRAS: "[envs]" } }
    command: ["--env", "dexart-bucket", "--episodes", "10", "--mode", "client", "--connect", "tcp/router:7447",
              "--json", "/out/summary.json", "--no-progress"]
    volumes: ["../runs:/out"]
    depends_on: [server]

# semmap on one machine: a Zenoh router, one container per service, and a simulated flight replayed
# through them live; the map lands in the `out` volume. `docker compose up` (README: "Running with
# docker compose"). A field deployment splits the services between the drone and the ground instead
# (deploy/edge/, deploy/ground/).
#
# Every command below is a `semmap` command (the image's entrypoint); tests/unit/test_deploy_compose.py
# validates this file against the Compose Specification and parses every command and healthcheck with
# semmap's own parser.
name: semmap

x-semmap: &semmap
  image: semmap:latest
  build:
    context: .
    dockerfile: deploy/Dockerfile
  init: true
  environment:
    # a client of the router; deploy/zenoh/client.json5 (in the image) names it and waits for it
    SEMMAP_MODE: client
    SEMMAP_ZENOH_CONFIG: /etc/semmap/zenoh/client.json5
  restart: on-failure
  # SIGTERM lets a service drain (up to 30 s) and the mapper write its last files
  stop_grace_period: 45s

x-healthcheck: &healthcheck
  interval: 30s
  timeout: 30s
  retries: 3
  # the analyzer loads torch and warms the model up before it declares its token
  start_period: 5m

services:
  router:
    image: eclipse/zenoh:1.10.1
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"
    restart: unless-stopped

  simulate:
    <<: *semmap
    # the embedded demo flight: passes over both crowds of the `square` scene, as `semmap demo` flies it
    # (--force: a later `docker compose up` replaces the bundle an earlier one left in the volume)
    command: ["simulate", "--out", "/data/bundle", "--force", "--scene", "square", "--pattern", "cover",
              "--frames", "0", "--speed", "10", "--fps", "5"]
    volumes:
      - data:/data
    restart: "no"

  mapper:
    <<: *semmap
    command: ["run", "mapper", "--instance", "mapper", "--out", "/out/map"]
    volumes:
      - out:/out
    depends_on:
      router:
        condition: service_started
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "semmap", "health", "mapper", "--instance", "mapper", "--timeout", "10"]

  projector:
    <<: *semmap
    # terrain, map origin and the telemetry clock offset come from the bundle
    command: ["run", "projector", "--instance", "projector-{host}", "--bundle", "/data/bundle"]
    volumes:
      - data:/data:ro
    depends_on:
      router:
        condition: service_started
      simulate:
        condition: service_completed_successfully
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "semmap", "health", "projector", "--instance", "projector-{host}", "--timeout", "10"]

  analyzer:
    # live: frames that arrive while it is busy are dropped (oldest first) and counted;
    # `docker compose up --scale analyzer=3` shares the drones: {host} (the container's hostname)
    # gives each replica its own instance id, which its healthcheck names too
    # (the bundle gives the telemetry clock offset, for the frames' working scale)
    <<: *semmap
    command: ["run", "analyzer", "--instance", "analyzer-{host}", "--bundle", "/data/bundle"]
    volumes:
      - data:/data:ro
    depends_on:
      router:
        condition: service_started
      simulate:
        condition: service_completed_successfully
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "semmap", "health", "analyzer", "--instance", "analyzer-{host}", "--timeout", "10"]

  groundstation:
    <<: *semmap
    # live.kml, the per-label KML/GeoJSON and preview.png (over the bundle's overview, with its truth)
    command: ["run", "groundstation", "--instance", "groundstation", "--out", "/out/groundstation",
              "--bundle", "/data/bundle"]
    volumes:
      - out:/out
      - data:/data:ro
    depends_on:
      mapper:
        condition: service_healthy
      simulate:
        condition: service_completed_successfully
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "semmap", "health", "groundstation", "--instance", "groundstation", "--timeout", "10"]

  replay:
    <<: *semmap
    # the flight at its recorded pace, as a drone would send it; the container ends with the flight
    command: ["run", "replay", "--instance", "replay", "--bundle", "/data/bundle"]
    volumes:
      - data:/data:ro
    depends_on:
      simulate:
        condition: service_completed_successfully
      analyzer:
        condition: service_healthy
      projector:
        condition: service_healthy
      mapper:
        condition: service_healthy
    restart: "no"
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "semmap", "health", "replay", "--instance", "replay", "--timeout", "10"]

volumes:
  # the mapper's and the ground station's files: docker compose cp mapper:/out/map ./map
  out:
  # the flight bundle(s)
  data:

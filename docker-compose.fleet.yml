# A fleet (docs/fleet.md): PostgreSQL, two twin-server replicas that share it (TWIN_FLEET=true,
# the same machine list), and four emulated rt-controllers without real-time spin, so that they
# share the host's cores. Each machine is owned by one replica at a time through a lease in the
# database; kill one replica and the other takes its machines over within the lease time.
# Docker cannot run on the project's development machines: tests/test_docker_compose.py checks
# this file against the settings classes, as it does docker-compose.yml.
#   TWIN_API_TOKEN=$(openssl rand -hex 24) docker compose -f docker-compose.fleet.yml up --build
# Replica a answers on 127.0.0.1:8000, replica b on 127.0.0.1:8001 (loopback only; either one
# answers any request and shows the same fleet view at /#/fleet). Replica a applies the schema
# migrations and b starts once a is healthy: two concurrent upgrades of one schema would race.
# The ADS ports are not published: only the replicas talk to the controllers.

x-rt-controller: &rt-controller
  build: .
  command: ["rt-controller"]
  healthcheck:
    # The ADS port accepts connections (the process prints its ready line only after that).
    test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 48898), 2).close()"]
    interval: 5s
    timeout: 3s
    retries: 12

x-rt-env: &rt-env
  RT_MACHINE_FILE: well_damped_ac_head      # a shipped machine, by name
  RT_PLANT_FILE: mismatch                   # a shipped plant, by name
  RT_BIND_HOST: 0.0.0.0
  RT_TCP_PORT: "48898"
  RT_ALLOWED_HOSTS: '["10.78.0.3", "10.78.0.4"]'   # only the two replicas may connect
  RT_SCHED_PRIORITY: "0"                    # no SCHED_FIFO: four loops share the host's cores
  RT_SPIN_US: "0"                           # sleep to each deadline, no busy-wait
  RT_PIN_CPU: "false"                       # not all four loops on the last core

x-twin-server: &twin-server
  build: .
  healthcheck:
    test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health', timeout=2)"]
    interval: 5s
    timeout: 3s
    retries: 12

x-twin-env: &twin-env
  TWIN_FLEET: "true"
  TWIN_HOST: 0.0.0.0
  TWIN_PORT: "8000"
  TWIN_DATABASE_URL: postgresql+psycopg://contour_twin:${POSTGRES_PASSWORD:-contour_twin}@postgres:5432/contour_twin
  TWIN_API_TOKEN: "${TWIN_API_TOKEN:?set TWIN_API_TOKEN, the replicas bind beyond loopback}"
  TWIN_LEASE_TTL_S: "3.0"
  TWIN_LEASE_RENEW_S: "1.0"
  TWIN_WORKERS: "2"
  # Every replica is configured with the same machines; the leases decide which one drives each.
  TWIN_MACHINES: >-
    [{"id": "m1", "ams_net_id": "10.78.0.11.1.1", "host": "10.78.0.11", "tcp_port": 48898},
     {"id": "m2", "ams_net_id": "10.78.0.12.1.1", "host": "10.78.0.12", "tcp_port": 48898},
     {"id": "m3", "ams_net_id": "10.78.0.13.1.1", "host": "10.78.0.13", "tcp_port": 48898},
     {"id": "m4", "ams_net_id": "10.78.0.14.1.1", "host": "10.78.0.14", "tcp_port": 48898}]

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: contour_twin
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-contour_twin}
      POSTGRES_DB: contour_twin
    volumes:
      - pgdata:/var/lib/postgresql/data
    networks: [fleet]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U contour_twin -d contour_twin"]
      interval: 2s
      retries: 30

  rt-controller-1:
    <<: *rt-controller
    environment:
      <<: *rt-env
      RT_AMS_NET_ID: 10.78.0.11.1.1
    networks:
      fleet:
        ipv4_address: 10.78.0.11

  rt-controller-2:
    <<: *rt-controller
    environment:
      <<: *rt-env
      RT_AMS_NET_ID: 10.78.0.12.1.1
    networks:
      fleet:
        ipv4_address: 10.78.0.12

  rt-controller-3:
    <<: *rt-controller
    environment:
      <<: *rt-env
      RT_AMS_NET_ID: 10.78.0.13.1.1
    networks:
      fleet:
        ipv4_address: 10.78.0.13

  rt-controller-4:
    <<: *rt-controller
    environment:
      <<: *rt-env
      RT_AMS_NET_ID: 10.78.0.14.1.1
    networks:
      fleet:
        ipv4_address: 10.78.0.14

  twin-server-a:
    <<: *twin-server
    command: ["twin-server", "--migrate"]   # the one replica that upgrades the schema
    depends_on:
      postgres:
        condition: service_healthy
      rt-controller-1:
        condition: service_healthy
      rt-controller-2:
        condition: service_healthy
      rt-controller-3:
        condition: service_healthy
      rt-controller-4:
        condition: service_healthy
    environment:
      <<: *twin-env
      TWIN_REPLICA_ID: twin-a
    networks:
      fleet:
        ipv4_address: 10.78.0.3
    ports:
      - "127.0.0.1:8000:8000"

  twin-server-b:
    <<: *twin-server
    command: ["twin-server"]                # the schema is a's to migrate
    depends_on:
      twin-server-a:
        condition: service_healthy
    environment:
      <<: *twin-env
      TWIN_REPLICA_ID: twin-b
    networks:
      fleet:
        ipv4_address: 10.78.0.4
    ports:
      - "127.0.0.1:8001:8000"

networks:
  fleet:
    ipam:
      config:
        - subnet: 10.78.0.0/24

volumes:
  pgdata:

# A coupled run in two containers: the parscale server and the Python mock DEM.
#   docker compose -f docker/compose.yaml up --build
# Results of the mock DEM land in docker/out/.
services:
  server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: parscale
    command: ["--example", "heated_bed", "--bind", "tcp://0.0.0.0:5557", "--log-level", "INFO"]
    ports:
      - "127.0.0.1:5557:5557"

  mock-dem:
    image: parscale
    depends_on:
      server:
        condition: service_healthy
    entrypoint: ["parscale", "mock-dem"]
    command: ["--server", "tcp://server:5557", "--steps", "20000", "--couple-every", "20",
              "--ranks", "2", "--out", "/out"]
    user: root
    volumes:
      - ./out:/out

# parscale coupling server.
#   docker build -f docker/Dockerfile -t parscale .
#   docker run --rm -p 127.0.0.1:5557:5557 parscale                 # built-in example scene
#   docker run --rm -p 127.0.0.1:5557:5557 -v $PWD/scene.toml:/scene.toml parscale \
#       --scene /scene.toml --bind tcp://0.0.0.0:5557
# Inside the container the server binds all interfaces so that the published port reaches it;
# publish it on 127.0.0.1 (as above) unless other machines must connect.
FROM python:3.11-slim

WORKDIR /opt/parscale
COPY pyproject.toml README.md ./
COPY protocol ./protocol
COPY server ./server
COPY client ./client
RUN pip install --no-cache-dir ".[plot]"

RUN useradd --create-home parscale
USER parscale
# numba's cache in the image: the kernels are compiled now, so a container's first step
# compiles nothing (`parscale compile` prints how long each took)
ENV NUMBA_CACHE_DIR=/home/parscale/.numba-cache
RUN parscale compile
EXPOSE 5557

HEALTHCHECK --interval=10s --timeout=5s --start-period=10s --retries=3 \
    CMD ["parscale", "ping", "--server", "tcp://127.0.0.1:5557", "--timeout", "3"]

ENTRYPOINT ["parscale", "serve"]
CMD ["--example", "heated_bed", "--bind", "tcp://0.0.0.0:5557"]

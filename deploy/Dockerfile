# One image for every lightdome service: docker-compose.yml runs it with a different command each.
# Build from the repository root:  docker build -f deploy/Dockerfile -t lightdome .
FROM python:3.11-slim-bookworm

# System libraries: Open3D needs libusb and libgomp; headless pyrender needs EGL/GL with Mesa;
# procps gives pgrep for the worker's health check.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libegl1 libgl1 libegl-mesa0 \
      libgl1-mesa-dri procps \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 \
    PYOPENGL_PLATFORM=egl

WORKDIR /opt/lightdome
# Dependencies first (cached across code changes), then the code.
COPY pyproject.toml README.md ./
COPY services ./services
# the dashboard's source; services/lightdome/web/dashboard links to it and the wheel takes its files
COPY web ./web
COPY deploy/rig-hardware.yaml /etc/lightdome/rig.yaml
# the versions `make setup` installs and the docs' figures were measured with
COPY deploy/constraints.txt ./deploy/constraints.txt
RUN pip install --no-cache-dir -c deploy/constraints.txt .

# Stores live in named volumes; nothing runs as root inside.
RUN useradd --create-home --uid 1000 lightdome \
 && mkdir -p /data/captures /data/objects /data/run \
 && chown -R lightdome /data
# The U2D2 (hardware profile) is a tty device: the dialout group may open it.
RUN usermod -aG dialout lightdome
USER lightdome
VOLUME ["/data/captures", "/data/objects"]

# The entry point is the same console script the tests run; compose passes the subcommand.
ENTRYPOINT ["lightdome"]
CMD ["--help"]

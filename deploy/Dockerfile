# One image for every part of the stack: the router (`vgf router`), the three services
# (`vgf slam|mapper|planner`) and the tools (`vgf up`, `vgf map ...`, `python -m pipeline.drone`).
#
#   docker build -f deploy/Dockerfile -t vgfnav:latest .
#
# The working directory is the source tree (/opt/vgf), so relative paths in deploy/vgf.toml
# (models/vgfnet_lite.onnx, runs/...) mean the same inside the image as in a checkout.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/vgf
# Dependencies first (cached while only the sources change).
COPY pyproject.toml README.md ./
COPY proto proto
COPY common common
COPY services services
COPY sim sim
COPY pipeline pipeline
RUN pip install -e '.[ros2,slam]'

COPY models models
COPY deploy deploy
# Zenoh configs where the compose files expect them; credentials and certificates are mounted over
# /etc/vgf/zenoh/secure at run time (never bake real secrets into an image).
RUN mkdir -p /etc/vgf && cp -r deploy/zenoh /etc/vgf/zenoh && mkdir -p /opt/vgf/runs/state

# Non-root at run time.
RUN useradd --system --home /opt/vgf vgf && chown -R vgf /opt/vgf/runs
USER vgf

EXPOSE 7447
CMD ["vgf", "--help"]

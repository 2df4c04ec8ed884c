# The simulated Koch-style arm as a robot client: MuJoCo rendering offscreen (EGL, Mesa), CAN bridge on a virtual bus,
# camera client over Zenoh. Build:  docker build -f docker/sim.Dockerfile -t nr3d-sim .
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libgl1 libgles2 libglvnd0 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md LICENSE ./
COPY nr3d_serve ./nr3d_serve
COPY export ./export
COPY clients ./clients
RUN pip install --no-cache-dir '.[sim]' && rm -rf /src
WORKDIR /
RUN useradd --create-home --uid 1000 nr3d
USER nr3d
ENV MUJOCO_GL=egl
ENTRYPOINT ["nr3d-sim"]
CMD ["eval", "--task", "touch_cube", "--episodes", "10", "--zenoh", "tcp/zenoh:7447"]

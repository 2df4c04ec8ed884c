# CPU serving image: onnxruntime only, no torch.
# Build from the repository root:  docker build -f docker/serve-cpu.Dockerfile -t nr3d-serve:cpu .
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md LICENSE ./
COPY nr3d_serve ./nr3d_serve
COPY export ./export
COPY clients ./clients
RUN pip wheel --no-cache-dir --wheel-dir /wheels .

FROM python:3.11-slim
# libgl/glib are not needed: opencv-python-headless has no GUI dependencies.
RUN useradd --create-home --uid 1000 nr3d
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels
USER nr3d
ENV NR3D_ZENOH_LISTEN=tcp/0.0.0.0:7447 \
    NR3D_THREADS=0
EXPOSE 8000 7447
# healthy = ready: the model is loaded and the Zenoh session is up (/readyz answers 503 until then)
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s \
  CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz').status==200 else 1)"
CMD ["uvicorn", "nr3d_serve.app:app", "--host", "0.0.0.0", "--port", "8000"]

# bimloc: multi-stage build. The builder has the -dev packages; the runtime image has only the
# shared libraries the binary links, plus libonnxruntime from the PyPI wheel.
FROM rust:1.95-bookworm AS builder
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
      pkg-config clang libclang-dev libopencv-dev libsqlite3-dev python3-pip unzip \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin bimloc \
 && cp target/release/bimloc /usr/local/bin/bimloc

# ONNX Runtime's shared library, from the onnxruntime wheel (as scripts/setup.sh takes it).
ARG ORT_VERSION=1.31.1
RUN python3 -m pip download -q --no-deps --only-binary=:all: -d /tmp/wheels "onnxruntime==${ORT_VERSION}" \
 && unzip -q /tmp/wheels/onnxruntime-${ORT_VERSION}-*.whl 'onnxruntime/capi/libonnxruntime.so*' -d /tmp/ort \
 && mkdir -p /opt/onnxruntime/lib \
 && cp /tmp/ort/onnxruntime/capi/libonnxruntime.so.* /opt/onnxruntime/lib/ \
 && ln -s "libonnxruntime.so.${ORT_VERSION}" /opt/onnxruntime/lib/libonnxruntime.so

FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
      ca-certificates curl libsqlite3-0 \
      libopencv-core406 libopencv-imgproc406 libopencv-features2d406 libopencv-calib3d406 libopencv-flann406 \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /data --create-home bimloc
COPY --from=builder /usr/local/bin/bimloc /usr/local/bin/bimloc
COPY --from=builder /opt/onnxruntime /opt/onnxruntime
ENV ORT_DYLIB_PATH=/opt/onnxruntime/lib/libonnxruntime.so \
    BIMLOC_BIND=0.0.0.0:8080 \
    BIMLOC_DB=/data/bimloc.db \
    BIMLOC_LOG_FORMAT=json
USER bimloc
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
  CMD curl -fsS http://127.0.0.1:8080/healthz || exit 1
# On 0.0.0.0 the service needs a token: pass -e BIMLOC_ADMIN_TOKEN=... (and BIMLOC_CLIENT_TOKEN).
ENTRYPOINT ["bimloc"]
CMD ["serve"]

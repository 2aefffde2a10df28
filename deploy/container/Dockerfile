# semmapd and the semmap CLI in a container (deploy/README.md). Built from the checkout's root:
#   docker build -f deploy/container/Dockerfile -t semmap:latest .
# Not built by CI (no image registry or daemon there): each step runs a script that CI does
# test (scripts/install-deps, scripts/build, `cmake --install`, deploy/container/runtime-packages).

# The build stage: the project's own install and build scripts, then the Debian layout of
# `cmake --install --prefix /usr` in a staging folder.
FROM debian:bookworm-slim AS build
WORKDIR /src
COPY . .
RUN scripts/install-deps
RUN SEMMAP_BUILD_DIR=/build scripts/build -DCMAKE_BUILD_TYPE=Release \
        -DSEMMAP_BUILD_TESTS=OFF -DSEMMAP_BUILD_BENCH=OFF \
    && DESTDIR=/staging cmake --install /build --prefix /usr \
    && deploy/container/runtime-packages /staging/usr/bin/semmapd /staging/usr/bin/semmap \
        > /staging/runtime-packages.txt

# The runtime stage: the Debian packages of the libraries the two programs load, nothing of the
# toolchain.
FROM debian:bookworm-slim
COPY --from=build /staging/runtime-packages.txt /tmp/runtime-packages.txt
RUN apt-get update \
    && xargs -a /tmp/runtime-packages.txt apt-get install -y --no-install-recommends \
    && rm -rf /var/lib/apt/lists/* /tmp/runtime-packages.txt
COPY --from=build /staging/usr/bin/semmapd /staging/usr/bin/semmap /usr/bin/
COPY --from=build /staging/etc/semmap/ /etc/semmap/
COPY --from=build /staging/usr/share/doc/semmap/ /usr/share/doc/semmap/
# A non-root user owns the store; its uid is the one deploy/kubernetes/statefulset.yaml runs as.
RUN groupadd --system --gid 10001 semmap \
    && useradd --system --uid 10001 --gid semmap --home-dir /var/lib/semmap \
        --shell /usr/sbin/nologin semmap \
    && install -d -o semmap -g semmap -m 0750 /var/lib/semmap
USER semmap
VOLUME /var/lib/semmap
EXPOSE 50051
# grpc.health.v1 through the CLI (no token needed; with TLS on the port set SEMMAP_TLS_CA).
HEALTHCHECK --interval=10s --timeout=6s --start-period=60s --retries=3 \
    CMD ["/usr/bin/semmap", "health", "--server", "127.0.0.1:50051", "--timeout-s", "5"]
# All interfaces: semmapd then refuses to start without TLS and tokens (--tls-cert, --tls-key,
# --auth-tokens, given as arguments of `docker run` or in a mounted config file) unless
# --insecure is given.
ENTRYPOINT ["/usr/bin/semmapd", "--config", "/etc/semmap/semmapd.toml", \
            "--data-dir", "/var/lib/semmap", "--listen", "0.0.0.0:50051"]

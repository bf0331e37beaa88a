# One CAV: convoy-agent, the libraries it loads, the local chat model. No shell, no
# embedder, no store, no SUMO. Built by deploy/build-images from a staged rootfs.
FROM scratch
COPY rootfs/ /
ENV CONVOY_CACHE=/opt/convoy HOME=/tmp
USER 10001:10001
ENTRYPOINT ["/usr/local/bin/convoy-agent"]

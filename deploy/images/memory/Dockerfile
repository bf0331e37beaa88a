# The shared memory: convoy-memory and the sentence embedder. Its store lives on a
# named volume at /store (owned by the service's user, so that a new volume is too).
# Built by deploy/build-images from a staged rootfs.
FROM scratch
COPY rootfs/ /
COPY --chown=10001:10001 owned/ /
ENV CONVOY_CACHE=/opt/convoy HOME=/tmp
USER 10001:10001
ENTRYPOINT ["/usr/local/bin/convoy-memory"]

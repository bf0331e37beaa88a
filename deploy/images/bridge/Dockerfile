# The bridge: convoy-bridge and SUMO (sumo, netconvert, their libraries and schemas).
# No model. SUMO's files of a run go to /work (owned by the bridge's user).
# Built by deploy/build-images from a staged rootfs.
FROM scratch
COPY rootfs/ /
COPY --chown=10001:10001 owned/ /
ENV SUMO_HOME=/opt/sumo CONVOY_CACHE=/opt/convoy HOME=/tmp
USER 10001:10001
ENTRYPOINT ["/usr/local/bin/convoy-bridge"]

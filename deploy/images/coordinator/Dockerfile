# The coordinator and the router: the `convoy` command (plots compile their font in).
# Built by deploy/build-images from a staged rootfs.
FROM scratch
COPY rootfs/ /
ENV CONVOY_CACHE=/opt/convoy HOME=/tmp
USER 10001:10001
ENTRYPOINT ["/usr/local/bin/convoy"]

# The service and a router from the images deploy/container/build.sh makes (docs/deploy.md,
# "Containers"). /etc/facecodec on the host holds what the router and the service read:
#   router-secure.json5       deploy/zenoh/router-secure.json5 (TLS on 7447, users, the ACL)
#   zenoh-users.txt           user:password lines (0600)
#   certs/                    deploy/make-test-ca.sh /etc/facecodec/certs, or your PKI (the
#                             router's certificate names "router", the host name used here)
#   zenoh-service.json5       deploy/zenoh/client-service.json5 with the service's password
#   admin.key                 the service's admin key (0600, readable by the image's user)
# (FACECODEC_ETC names another folder; FACECODEC_ROUTER_PORT and FACECODEC_SERVICE_PORT other
# host ports.) Every file must be readable by the images' users (zenohd, facecodec).
# Start: podman-compose -f deploy/container/compose.yaml up -d ; stop: ... down
name: facecodec
services:
  router:
    image: localhost/facecodec-router:0.1.0
    command: ["-c", "/etc/facecodec/router-secure.json5"]
    volumes:
      - ${FACECODEC_ETC:-/etc/facecodec}:/etc/facecodec:ro
    ports:
      - "${FACECODEC_ROUTER_PORT:-7447}:7447"
    restart: on-failure
  service:
    image: localhost/facecodec:0.1.0
    depends_on:
      - router
    command:
      - facecodec-service
      - --data-dir=/var/lib/facecodec
      - --host=0.0.0.0
      - --port=8750
      - --admin-key-file=/etc/facecodec/admin.key
      - --zenoh-mode=client
      - --zenoh-connect=tls/router:7447
      - --zenoh-config=/etc/facecodec/zenoh-service.json5
      - --log-level=info
    volumes:
      - facecodec-data:/var/lib/facecodec
      - ${FACECODEC_ETC:-/etc/facecodec}:/etc/facecodec:ro
    ports:
      - "127.0.0.1:${FACECODEC_SERVICE_PORT:-8750}:8750"   # behind deploy/nginx/ for TLS
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8750/healthz', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 3
    restart: on-failure
volumes:
  facecodec-data: {}

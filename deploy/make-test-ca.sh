#!/usr/bin/env bash
# A throwaway test CA and certificates for the zenoh routers and clients (TLS, mTLS), in DIR.
# For tests and trials only: two-day validity, unencrypted keys. A deployment uses its own PKI.
#   deploy/make-test-ca.sh DIR [CLIENT_CN ...]     e.g. deploy/make-test-ca.sh certs encoder.acme decoder.acme service
# Writes ca.pem, router.pem + router.pk8.key (CN router.local, SAN localhost, router and 127.0.0.1), and
# per client <CN>.pem + <CN>.pk8.key (the common name is the ACL subject, transport/access.py).
set -euo pipefail
dir=${1:?usage: make-test-ca.sh DIR [CLIENT_CN ...]}
shift
mkdir -p "$dir"
cd "$dir"
openssl req -x509 -newkey rsa:2048 -nodes -keyout ca.key -out ca.pem -days 2 -subj "/CN=facecodec-test-ca" 2>/dev/null
make_cert() { # file common-name subject-alt-names
  openssl req -newkey rsa:2048 -nodes -keyout "$1.key" -out "$1.csr" -subj "/CN=$2" 2>/dev/null
  printf "subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n" "$3" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -out "$1.pem" -days 2 -extfile "$1.ext" 2>/dev/null
  openssl pkcs8 -topk8 -nocrypt -in "$1.key" -out "$1.pk8.key"   # rustls reads PKCS#8
  rm -f "$1.csr" "$1.ext" "$1.key"
}
make_cert router router.local "DNS:localhost,DNS:router,IP:127.0.0.1"
for cn in "$@"; do
  make_cert "$cn" "$cn" "DNS:$cn"
done
echo "test CA and certificates in $dir"

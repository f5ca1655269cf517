#!/usr/bin/env bash
# Make a private CA and certificates for a pigps deployment (never commit the output).
#   deploy/make-certs.sh OUT_DIR ROUTER_HOST [CLIENT_NAME ...]
# OUT_DIR gets ca.pem/ca.key, router.pem/router.key (for ROUTER_HOST: a DNS name or an
# IP address) and, for mutual TLS, CLIENT.pem/CLIENT.key for each CLIENT_NAME.
set -euo pipefail
out=${1:?usage: make-certs.sh OUT_DIR ROUTER_HOST [CLIENT_NAME ...]}
host=${2:?usage: make-certs.sh OUT_DIR ROUTER_HOST [CLIENT_NAME ...]}
shift 2
mkdir -p "$out"
cd "$out"
umask 077
openssl req -x509 -newkey rsa:2048 -nodes -days 365 -subj "/CN=pigps-ca" \
  -keyout ca.key -out ca.pem 2>/dev/null
if [[ $host =~ ^[0-9.]+$ ]]; then san="IP:$host"; else san="DNS:$host"; fi
issue() {  # name common-name subject-alt-name
  openssl req -newkey rsa:2048 -nodes -subj "/CN=$2" -keyout "$1.key" -out "$1.csr" 2>/dev/null
  printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\n' "$3" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days 365 \
    -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
issue router "$host" "$san"
for client in "$@"; do
  issue "$client" "$client" "DNS:$client"
done
echo "certificates in $out: ca.pem, router.pem/key${*:+, }$*"

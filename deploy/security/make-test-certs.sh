#!/usr/bin/env bash
# Make TEST-ONLY certificates for the gravnav mutual-TLS configuration.
#
#   deploy/security/make-test-certs.sh OUTDIR
#
# Writes into OUTDIR (required; created if missing, never the repository by default):
#   ca.pem / ca-key.pem          a throw-away certificate authority
#   router.pem / router-key.pem  the router's certificate, SAN DNS:localhost, IP:127.0.0.1
#                                (add your router host's name/address for several hosts)
#   client.pem / client-key.pem  one client certificate (CN gravnav-client)
# The keys are unencrypted and the CA key sits next to them: for tests and trials
# only. Use your organisation's PKI for a real deployment.
set -euo pipefail

if [[ $# -ne 1 ]]; then
  echo "usage: $0 OUTDIR   (e.g. /tmp/gravnav-certs)" >&2
  exit 2
fi
command -v openssl >/dev/null || { echo "error: openssl not found" >&2; exit 1; }
out="$1"
mkdir -p "$out"
cd "$out"
days=30

# Certificate authority.
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -sha256 -days "$days" \
  -keyout ca-key.pem -out ca.pem -subj "/CN=gravnav test CA" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null

sign() {  # sign NAME CN EXTENSIONS
  local name="$1" cn="$2" ext="$3"
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -sha256 -keyout "$name-key.pem" -out "$name.csr" -subj "/CN=$cn" 2>/dev/null
  printf '%s\n' "$ext" > "$name.ext"
  openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial \
    -days "$days" -sha256 -extfile "$name.ext" -out "$name.pem" 2>/dev/null
  rm -f "$name.csr" "$name.ext"
}

sign router localhost "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=DNS:localhost,IP:127.0.0.1"

sign client gravnav-client "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth,serverAuth
subjectAltName=DNS:gravnav-client"

rm -f ca.srl
chmod 600 ./*-key.pem
echo "test certificates written to $out"

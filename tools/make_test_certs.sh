#!/usr/bin/env bash
# Make a throw-away certificate authority and certificates for the secured Zenoh mode (tests, demos).
#
#   tools/make_test_certs.sh OUT_DIR IDENTITY [IDENTITY ...]
#
# Writes OUT_DIR/ca.pem (+ ca.key), OUT_DIR/router.pem/.key (CN=router,
# subjectAltName=DNS:localhost,IP:127.0.0.1 - the name a client checks when it connects to
# tls/localhost:PORT or tls/127.0.0.1:PORT) and, for every IDENTITY, OUT_DIR/IDENTITY.pem/.key with
# CN=IDENTITY: the name the router's access control matches in `cert_common_names`.
# Keys are ECDSA P-256 in PKCS#8 (what rustls reads). Extra router names: ROUTER_SAN="DNS:or1-hub,IP:10.0.0.2".
# NOT for clinical use: a real deployment takes its certificates from the hospital's PKI.
set -euo pipefail
if [ $# -lt 1 ]; then
  echo "usage: $0 OUT_DIR [IDENTITY ...]" >&2
  exit 2
fi
out=$1; shift
days=${CERT_DAYS:-30}
san="DNS:localhost,IP:127.0.0.1${ROUTER_SAN:+,$ROUTER_SAN}"
mkdir -p "$out"
umask 077
key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [ ! -f "$out/ca.pem" ]; then
  key "$out/ca.key"
  openssl req -x509 -new -key "$out/ca.key" -sha256 -days "$days" -subj "/CN=mcps-test-ca" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem" 2>/dev/null
fi

sign() {  # name cn extfile-content
  local name=$1 cn=$2 ext=$3
  key "$out/$name.key"
  openssl req -new -key "$out/$name.key" -subj "/CN=$cn" -out "$out/$name.csr" 2>/dev/null
  printf '%s\n' "$ext" > "$out/$name.ext"
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
    -days "$days" -sha256 -extfile "$out/$name.ext" -out "$out/$name.pem" 2>/dev/null
  rm -f "$out/$name.csr" "$out/$name.ext"
}

sign router router "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san"

for id in "$@"; do
  case "$id" in
    router|ca|*[!A-Za-z0-9_.-]*) echo "invalid identity '$id'" >&2; exit 2 ;;
  esac
  sign "$id" "$id" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
done
chmod 644 "$out"/*.pem
echo "certificates in $out: ca.pem router.pem $(printf '%s.pem ' "$@")"

#!/usr/bin/env bash
# A CA and the certificates of a zenvio site for mutual TLS (deploy/README.md, "TLS").
#   deploy/make-certs.sh OUT_DIR ROUTER_HOST [CLIENT_NAME ...]
# writes OUT_DIR/{ca.crt,ca.key}, OUT_DIR/router.{crt,key} (subjectAltName = ROUTER_HOST,
# the name clients connect to) and OUT_DIR/<CLIENT_NAME>/client.{crt,key} per client
# (default: one client, "client", in OUT_DIR itself). All X.509 v3: Zenoh's TLS (rustls)
# refuses v1 certificates ("UnsupportedCertVersion"). An existing CA in OUT_DIR is reused.
# The router's certificate is server-only (serverAuth), the clients' client-only (clientAuth):
# the router's key cannot be used to join the site as a client. This makes TLS only, no
# authorization: `zenvio site init` (deploy/README.md "A site with access control") also
# writes the router's access control, bound to these certificates' common names.
# For production use your own PKI; this is for trials and tests.
set -euo pipefail
out="${1:?usage: make-certs.sh OUT_DIR ROUTER_HOST [CLIENT_NAME ...]}"
host="${2:?usage: make-certs.sh OUT_DIR ROUTER_HOST [CLIENT_NAME ...]}"
shift 2
mkdir -p "$out"
days="${ZENVIO_CERT_DAYS:-365}"
if [ ! -f "$out/ca.crt" ]; then
  openssl req -x509 -newkey rsa:2048 -nodes -days "$days" -subj /CN=zenvio-ca \
      -addext basicConstraints=critical,CA:TRUE -addext keyUsage=critical,keyCertSign,cRLSign \
      -keyout "$out/ca.key" -out "$out/ca.crt" 2>/dev/null
fi
case "$host" in
  *[!0-9.]*) san="DNS:$host" ;;
  *) san="IP:$host" ;;
esac
sign() {  # sign NAME_DIR CN EXTENSIONS
  openssl req -newkey rsa:2048 -nodes -subj "/CN=$2" -keyout "$1.key" -out "$1.csr" 2>/dev/null
  openssl x509 -req -in "$1.csr" -CA "$out/ca.crt" -CAkey "$out/ca.key" -CAcreateserial -days "$days" \
      -extfile <(printf '%s\n' "$3") -out "$1.crt" 2>/dev/null
  rm -f "$1.csr"
}
sign "$out/router" "$host" "basicConstraints=CA:FALSE
subjectAltName=$san
extendedKeyUsage=serverAuth"
if [ $# -eq 0 ]; then
  set -- ""
fi
for name in "$@"; do
  dir="$out/$name"
  mkdir -p "$dir"
  sign "$dir/client" "${name:-client}" "basicConstraints=CA:FALSE
extendedKeyUsage=clientAuth"
done
chmod 600 "$out"/*.key "$out"/*/client.key 2>/dev/null || chmod 600 "$out"/*.key
echo "certificates in $out (router: $san)" >&2

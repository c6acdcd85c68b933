#!/usr/bin/env bash
# Certificates for the bus: one CA, one X.509 v3 certificate per participant (CN = its name), mTLS.
#
#   deploy/certs.sh OUT_DIR [--router-san SAN[,SAN...]] [--days N] [--names "router sim ..."]
#
# Writes into OUT_DIR (created, mode 700):
#   ca.crt ca.key                    the bus CA (reused when OUT_DIR already has one, so adding a participant
#                                    later does not invalidate the others)
#   NAME.crt NAME.key                for each participant: router sim arm irm mpc recorder launch runner guest
#   intruder-ca.crt intruder.crt/key a certificate from a *different* CA, for tests that must be refused
#   .gitignore                       "*": keys never end up in a commit, wherever OUT_DIR is
#
# The router's certificate carries the names clients dial (subjectAltName); rustls checks them. Give every
# address or DNS name of the router host: --router-san "DNS:ops.local,IP:192.168.1.10" (always added:
# DNS:localhost, IP:127.0.0.1). ACL subjects match the CN (cert_common_names), so CN = service name.
# Keys are EC P-256 (fast, supported by rustls); certificates are v3 (rustls refuses v1) with
# serverAuth + clientAuth, valid --days (default 825).
set -euo pipefail

usage() { sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-2}"; }

[[ $# -ge 1 ]] || usage
case "$1" in -h|--help) usage 0 ;; esac
OUT="$1"; shift
ROUTER_SAN=""
DAYS=825
NAMES="router sim arm irm mpc recorder launch runner guest"
while [[ $# -gt 0 ]]; do
  case "$1" in
    --router-san) ROUTER_SAN="$2"; shift 2 ;;
    --days) DAYS="$2"; shift 2 ;;
    --names) NAMES="$2"; shift 2 ;;
    -h|--help) usage 0 ;;
    *) echo "certs.sh: unknown argument $1 (valid: --router-san, --days, --names)" >&2; exit 2 ;;
  esac
done
command -v openssl >/dev/null || { echo "certs.sh: openssl not found" >&2; exit 1; }

mkdir -p "$OUT"
chmod 700 "$OUT"
printf '*\n' > "$OUT/.gitignore"
umask 077

new_key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

# make_ca PREFIX CN
make_ca() {
  local prefix="$1" cn="$2"
  if [[ -f "$OUT/$prefix.key" && -f "$OUT/$prefix.crt" ]]; then
    return
  fi
  new_key "$OUT/$prefix.key"
  openssl req -x509 -new -key "$OUT/$prefix.key" -sha256 -days "$DAYS" -subj "/O=irmpc/CN=$cn" \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -addext "subjectKeyIdentifier=hash" \
    -out "$OUT/$prefix.crt"
}

# make_cert NAME CA_PREFIX SAN
make_cert() {
  local name="$1" ca="$2" san="$3" ext
  new_key "$OUT/$name.key"
  openssl req -new -key "$OUT/$name.key" -subj "/O=irmpc/CN=$name" -out "$OUT/$name.csr"
  ext="$(mktemp)"
  cat > "$ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectKeyIdentifier=hash
authorityKeyIdentifier=keyid
subjectAltName=$san
EOF
  openssl x509 -req -in "$OUT/$name.csr" -CA "$OUT/$ca.crt" -CAkey "$OUT/$ca.key" -CAcreateserial \
    -sha256 -days "$DAYS" -extfile "$ext" -out "$OUT/$name.crt" 2>/dev/null
  rm -f "$ext" "$OUT/$name.csr"
}

make_ca ca "irmpc bus CA"
make_ca intruder-ca "not the irmpc CA"

for name in $NAMES; do
  san="DNS:$name"
  if [[ "$name" == router ]]; then
    san="DNS:router,DNS:localhost,IP:127.0.0.1${ROUTER_SAN:+,$ROUTER_SAN}"
  fi
  make_cert "$name" ca "$san"
done
# Same SANs as the real router, so only the CA tells it apart.
make_cert intruder intruder-ca "DNS:intruder,DNS:localhost,IP:127.0.0.1${ROUTER_SAN:+,$ROUTER_SAN}"
rm -f "$OUT"/*.srl

chmod 600 "$OUT"/*.key
chmod 644 "$OUT"/*.crt
echo "certs.sh: wrote CA and certificates for: $NAMES intruder -> $OUT"

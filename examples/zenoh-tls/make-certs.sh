#!/usr/bin/env bash
# Makes a private certificate authority and the certificates of examples/zenoh-tls with openssl:
#
#   bash examples/zenoh-tls/make-certs.sh DIR [CLIENT ...]
#
# DIR/ca.pem (the authority every peer trusts), DIR/sim.pem and DIR/sim-key.pem (the
# simulator's, valid for localhost and 127.0.0.1: add the simulator machine's name or address
# to SIM_NAMES, e.g. SIM_NAMES="DNS:sim.lan,IP:10.0.0.5"), and for each CLIENT (default:
# agent) DIR/CLIENT.pem and DIR/CLIENT-key.pem, whose common name is CLIENT: the name that
# simulator.json5's access control lists. Keep DIR/ca-key.pem off the peers: whoever holds it
# can make certificates. Certificates last DAYS days (default 365).
set -euo pipefail
[ $# -ge 1 ] || { echo "usage: bash make-certs.sh DIR [CLIENT ...]" >&2; exit 2; }
dir=$1; shift
if [ $# -gt 0 ]; then clients=("$@"); else clients=(agent); fi
days="${DAYS:-365}"
sim_names="${SIM_NAMES:-DNS:localhost,IP:127.0.0.1}"
command -v openssl >/dev/null || { echo "error: openssl not found (Debian: apt-get install openssl)" >&2; exit 1; }
mkdir -p "$dir"
cd "$dir"
key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }
# The authority.
key ca-key.pem
openssl req -x509 -new -key ca-key.pem -out ca.pem -days "$days" -subj "/CN=wmrun example CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign"
# One certificate signed by the authority: NAME, its extensions.
issue() {
    local name=$1 ext=$2
    key "$name-key.pem"
    openssl req -new -key "$name-key.pem" -out "$name.csr" -subj "/CN=$name"
    printf '%b' "$ext" > "$name.ext"
    openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial \
        -out "$name.pem" -days "$days" -extfile "$name.ext" 2>/dev/null
    rm -f "$name.csr" "$name.ext"
}
issue sim "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\nsubjectAltName=$sim_names\n"
for c in "${clients[@]}"; do
    issue "$c" "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=clientAuth\nsubjectAltName=DNS:$c\n"
done
rm -f ca.srl
echo "certificates in $PWD: ca.pem, sim.pem, ${clients[*]/%/.pem}"

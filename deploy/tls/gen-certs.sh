#!/usr/bin/env bash
# Generate TEST certificate material for dfd's Zenoh TLS / mTLS endpoints.
#
#   deploy/tls/gen-certs.sh DIR
#
# Writes into DIR (created if missing):
#   ca.pem, ca.key            a throw-away certificate authority
#   learner.pem, learner.key  server + client cert, CN "learner"
#   router.pem, router.key    server + client cert, CN "router"
#   worker.pem, worker.key    client cert, CN "worker" (shared by every worker)
#
# Server certificates carry the SANs DNS:localhost, IP:127.0.0.1, DNS:learner,
# DNS:router, plus whatever DFD_TLS_EXTRA_SANS adds (comma-separated, in openssl
# syntax, e.g. "DNS:learner.lab,IP:10.77.0.1").
#
# Environment:
#   DFD_TLS_EXTRA_SANS  extra subjectAltName entries for learner and router certs
#   DFD_TLS_DAYS        validity in days (default 30)
#   OPENSSL             openssl binary (default: openssl on PATH)
#
# This is test material. A real deployment should issue certificates from its
# own CA and keep ca.key off the hosts that run learners and workers.
set -euo pipefail

usage() {
    echo "usage: $0 DIR" >&2
    exit 2
}

[[ $# -eq 1 ]] || usage
out=$1
openssl_bin=${OPENSSL:-openssl}
days=${DFD_TLS_DAYS:-30}
extra_sans=${DFD_TLS_EXTRA_SANS:-}

command -v "$openssl_bin" >/dev/null 2>&1 || {
    echo "error: '$openssl_bin' not found; install openssl" >&2
    exit 1
}
[[ $days =~ ^[1-9][0-9]*$ ]] || {
    echo "error: DFD_TLS_DAYS must be a positive integer, got '$days'" >&2
    exit 2
}
if [[ -n $extra_sans ]] && ! [[ $extra_sans =~ ^((DNS|IP):[A-Za-z0-9.:*-]+)(,(DNS|IP):[A-Za-z0-9.:*-]+)*$ ]]; then
    echo "error: DFD_TLS_EXTRA_SANS must look like 'DNS:name,IP:10.0.0.1', got '$extra_sans'" >&2
    exit 2
fi

mkdir -p "$out"
umask 077
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

server_sans="DNS:localhost,IP:127.0.0.1,DNS:learner,DNS:router"
[[ -z $extra_sans ]] || server_sans="$server_sans,$extra_sans"

# P-256 keys in PKCS#8 ("BEGIN PRIVATE KEY"): fast to generate, and the key
# format every rustls-based Zenoh release reads.
newkey() {
    "$openssl_bin" genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
}

newkey "$out/ca.key"
"$openssl_bin" req -x509 -new -key "$out/ca.key" -sha256 -days "$days" \
    -subj "/O=dfd test/CN=dfd test CA" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -addext "subjectKeyIdentifier=hash" \
    -out "$out/ca.pem"

# leaf NAME CN EKU SANS
leaf() {
    local name=$1 cn=$2 eku=$3 sans=$4
    newkey "$out/$name.key"
    "$openssl_bin" req -new -key "$out/$name.key" -subj "/O=dfd test/CN=$cn" \
        -out "$work/$name.csr"
    {
        echo "basicConstraints=critical,CA:FALSE"
        echo "keyUsage=critical,digitalSignature"
        echo "extendedKeyUsage=$eku"
        echo "subjectKeyIdentifier=hash"
        echo "authorityKeyIdentifier=keyid"
        echo "subjectAltName=$sans"
    } >"$work/$name.ext"
    "$openssl_bin" x509 -req -in "$work/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
        -CAcreateserial -CAserial "$work/ca.srl" -sha256 -days "$days" \
        -extfile "$work/$name.ext" -out "$out/$name.pem" 2>/dev/null
    "$openssl_bin" verify -CAfile "$out/ca.pem" "$out/$name.pem" >/dev/null
}

leaf learner learner "serverAuth,clientAuth" "$server_sans"
leaf router router "serverAuth,clientAuth" "$server_sans"
leaf worker worker "clientAuth" "DNS:worker"

# Certificates are public; keys stay owner-only (umask 077 above).
chmod 644 "$out"/*.pem

echo "wrote test TLS material to $out (valid $days days):"
for f in ca learner router worker; do
    subject=$("$openssl_bin" x509 -in "$out/$f.pem" -noout -subject | sed 's/^subject=//')
    echo "  $out/$f.pem  $subject"
    echo "  $out/$f.key"
done
echo "  server SANs: $server_sans"

#!/usr/bin/env bash
# Certificates for an RFM deployment with mutual TLS (deploy/zenoh/server-mtls-acl.json5):
# a CA, the server's certificate, and one client certificate per identity whose common name (CN)
# is the identity (the client_id it may use; zenoh's access control matches cert_common_names).
#
#   deploy/tls/make-certs.sh [-d DAYS] [-n SERVER_NAMES] [-r ROLES.toml] [-R] OUT_DIR [IDENTITY ...]
#
#   -d DAYS          validity of the new certificates (default 825)
#   -n SERVER_NAMES  subjectAltName of the server's certificate: the names clients connect to
#                    (default "DNS:localhost,IP:127.0.0.1"; e.g. "DNS:rfm.lab.example,IP:10.0.0.5")
#   -r ROLES.toml    also issue a certificate for every identity of this roles file except the
#                    server's (deploy/access/roles.example.toml; needs python3 >= 3.11)
#   -R               router mode: the server's certificate may also authenticate the RFM server
#                    as a client (extendedKeyUsage serverAuth,clientAuth), for a server whose session
#                    connects to a separate zenoh router running the generated rules. Without it the
#                    server's certificate is serverAuth only: in server-*-acl.json5 and
#                    router-secure.json5 the server is the listening instance (its session local),
#                    and a client presenting a clientAuth server certificate would be a superuser.
#
# Writes OUT_DIR/ca.pem, ca-key.pem, server.pem, server-key.pem and, per identity,
# OUT_DIR/clients/<identity>.pem and <identity>-key.pem (EC P-256 keys, PKCS#8). An existing CA
# in OUT_DIR is reused (to issue more identities later); existing certificates are not
# overwritten (delete them first to reissue). Install on the server: ca.pem, server.pem,
# server-key.pem (/etc/rfm/tls/); on each client: ca.pem and its own pair. ca-key.pem never
# leaves the machine that issues certificates. See docs/security.md.
set -euo pipefail

days=825
server_names="DNS:localhost,IP:127.0.0.1"
roles=""
server_eku="serverAuth"
usage() { sed -n '2,25p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
while getopts "d:n:r:Rh" opt; do
  case "$opt" in
    d) days="$OPTARG" ;;
    n) server_names="$OPTARG" ;;
    r) roles="$OPTARG" ;;
    R) server_eku="serverAuth,clientAuth" ;;
    *) usage ;;
  esac
done
shift $((OPTIND - 1))
[ $# -ge 1 ] || { echo "make-certs.sh: error: OUT_DIR missing (see make-certs.sh -h)" >&2; exit 2; }
out="$1"; shift
ids=("$@")
if [ -n "$roles" ]; then
  [ -r "$roles" ] || { echo "make-certs.sh: error: -r $roles: cannot read it" >&2; exit 2; }
  mapfile -t from_roles < <(python3 -c '
import sys, tomllib
roles = tomllib.load(open(sys.argv[1], "rb")).get("roles", {})
print("\n".join(sorted(i for i, r in roles.items() if r != "server")))' "$roles")
  ids+=("${from_roles[@]}")
fi
[ ${#ids[@]} -ge 1 ] || { echo "make-certs.sh: error: no identity given (arguments or -r ROLES.toml)" >&2; exit 2; }
for id in "${ids[@]}"; do
  [[ "$id" =~ ^[A-Za-z0-9_.-]{1,128}$ ]] || {
    echo "make-certs.sh: error: identity '$id' is not one key chunk without ':' (1-128 of A-Z a-z 0-9 _ . -)" >&2; exit 2; }
done
command -v openssl >/dev/null || { echo "make-certs.sh: error: openssl not found" >&2; exit 2; }

umask 077
mkdir -p "$out/clients"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [ ! -f "$out/ca.pem" ]; then
  key "$out/ca-key.pem"
  openssl req -x509 -new -key "$out/ca-key.pem" -sha256 -days "$days" -subj "/CN=RFM CA" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" -out "$out/ca.pem"
  echo "CA: $out/ca.pem"
fi

# issue NAME CN EXTFILE_TEXT: OUT/NAME.pem and OUT/NAME-key.pem signed by the CA
issue() {
  local base="$1" cn="$2" ext="$3"
  if [ -f "$base.pem" ]; then echo "kept: $base.pem (exists)"; return; fi
  key "$base-key.pem"
  openssl req -new -key "$base-key.pem" -subj "/CN=$cn" -out "$tmp/req.csr"
  printf '%s\n' "$ext" > "$tmp/ext.cnf"
  openssl x509 -req -in "$tmp/req.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" -CAcreateserial \
    -CAserial "$tmp/ca.srl" -days "$days" -sha256 -extfile "$tmp/ext.cnf" -out "$base.pem" 2>/dev/null
  echo "issued: $base.pem (CN=$cn)"
}

issue "$out/server" "rfm-server" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=$server_eku
subjectAltName=$server_names"
for id in "${ids[@]}"; do
  issue "$out/clients/$id" "$id" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
done
# certificates are public (0644); private keys stay 0600
for f in "$out"/ca.pem "$out"/server.pem "$out"/clients/*.pem; do
  case "$f" in *-key.pem) ;; *) chmod 0644 "$f" ;; esac
done

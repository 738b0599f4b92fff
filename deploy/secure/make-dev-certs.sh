#!/usr/bin/env bash
# Makes a development CA, the certificates and passwords of a secure Foresight network, and
# the ready-to-use configuration files, from the templates next to this script.
#
#   deploy/secure/make-dev-certs.sh OUT_DIR [ROUTER_NAME...]
#
# ROUTER_NAME: the host names and IP addresses clients and daemons use to reach the router
# (its certificate must name them; default: localhost 127.0.0.1). Writes into OUT_DIR:
#   ca.pem                      the CA every node trusts (its key ca.key stays here: keep it
#                               offline in production)
#   router.pem/.key             the router's certificate (server side of every TLS link)
#   foresightd.pem/.key         the daemons' certificate, CN "foresightd" (mutual TLS)
#   users.txt                   the router's user:password dictionary (foresightd, client, admin)
#   router.json5                the router (TLS, user/password, access control)
#   daemon.json5, foresightd.toml   a daemon connecting to the router with mutual TLS
#   client.json5, admin.json5   Zenoh configs of a client and of an administrator
# Passwords are random; the files holding them are readable by their owner only.
# FORESIGHT_SECURE_DIR: the directory the configs name instead of OUT_DIR, where the files
# will be read from elsewhere (e.g. /etc/foresight/secure inside a container).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
out="${1:?usage: $0 OUT_DIR [ROUTER_NAME...]}"
shift
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(localhost 127.0.0.1)
mkdir -p "$out"
out="$(cd "$out" && pwd)"
umask 077
cd "$out"

san=""
for n in "${names[@]}"; do
  if [[ "$n" =~ ^[0-9.]+$ || "$n" == *:* ]]; then san+="IP:$n,"; else san+="DNS:$n,"; fi
done
san="${san%,}"

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

key ca.key
openssl req -x509 -new -key ca.key -sha256 -days 825 -subj "/CN=Foresight development CA" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -out ca.pem 2>/dev/null

# leaf NAME SAN: a certificate for both TLS sides (a daemon is the client of its link).
leaf() {
  key "$1.key"
  openssl req -new -key "$1.key" -subj "/CN=$1" -out "$1.csr" 2>/dev/null
  printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=%s\n' "$2" >"$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days 825 -sha256 \
    -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
leaf router "$san"
leaf foresightd "DNS:foresightd"
rm -f ca.srl

pw() { openssl rand -hex 16; }
pw_daemon="$(pw)"
pw_client="$(pw)"
pw_admin="$(pw)"
printf 'foresightd:%s\nclient:%s\nadmin:%s\n' "$pw_daemon" "$pw_client" "$pw_admin" >users.txt

# fill TEMPLATE OUT USER PASSWORD
dir_in_config="${FORESIGHT_SECURE_DIR:-$out}"
fill() {
  sed -e "s|@DIR@|$dir_in_config|g" -e "s|@ROUTER@|${names[0]}|g" -e "s|@USER@|$3|g" -e "s|@PASSWORD@|$4|g" \
    "$here/$1" >"$2"
}
fill router.json5 router.json5 "" ""
fill daemon.json5 daemon.json5 foresightd "$pw_daemon"
fill foresightd.toml foresightd.toml "" ""
fill client.json5 client.json5 client "$pw_client"
fill client.json5 admin.json5 admin "$pw_admin"
# Certificates are public; keys and passwords stay private.
chmod 644 ca.pem router.pem foresightd.pem
echo "wrote the CA, certificates, passwords and configs to $out (router names: ${names[*]})"

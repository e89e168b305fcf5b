#!/usr/bin/env bash
# Make the secrets of a secure lab (see docs/security.md):
#
#   deploy/zenoh/mksecrets.sh [-d DIR] [-u USER]... [NAME_OR_ADDRESS]...
#
# into DIR (default deploy/zenoh/secrets, mode 0700, files 0600):
#   ca.pem, ca.key          the lab's certificate authority (EC P-256, 10 years)
#   server.pem, server.key  the router's certificate, signed by the CA, for
#                           localhost, 127.0.0.1 and each NAME_OR_ADDRESS
#                           (default: this host's name)
#   users.txt               the router's dictionary, one "user:password" line each
#   USER.json5              each user's client settings (from node.json5.in):
#                           the CA to trust, its user and password
# Users: controller bridge sim mirror mocap ctl (adp-service ctl: the only user
# the router lets send mission requests), plus each -u USER (a dashboard,
# a second motion-capture machine...).
#
# Only what is missing is made; nothing is ever overwritten, so running it
# again adds users or re-makes a deleted USER.json5 with the same password.
# To rotate a password, delete its line from users.txt and its USER.json5.
# To re-issue the router's certificate (new names), delete server.*.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
dir=deploy/zenoh/secrets
users=(controller bridge sim mirror mocap ctl)
while getopts "d:u:h" opt; do
  case $opt in
    d) dir=$OPTARG ;;
    u) users+=("$OPTARG") ;;
    *) sed -n '2,21p' "$0" | sed 's/^# \{0,1\}//'; exit 2 ;;
  esac
done
shift $((OPTIND - 1))
names=("$@")
[ ${#names[@]} -gt 0 ] || names=("$(hostname)")

command -v openssl >/dev/null || { echo "mksecrets.sh: openssl is not installed" >&2; exit 1; }
case $dir in *[\"\\]*) echo "mksecrets.sh: DIR must not contain quotes or backslashes: $dir" >&2; exit 2 ;; esac
for u in "${users[@]}"; do
  [[ $u =~ ^[A-Za-z0-9_-]{1,32}$ ]] || { echo "mksecrets.sh: bad user name: $u" >&2; exit 2; }
done

umask 077
mkdir -p "$dir"
chmod 700 "$dir"
ec=(-newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes)

if [ ! -e "$dir/ca.pem" ]; then
  openssl req -x509 "${ec[@]}" -keyout "$dir/ca.key" -out "$dir/ca.pem" -days 3650 \
    -subj "/CN=adp-lab-ca $(hostname) $(date +%F)" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
  echo "made $dir/ca.pem (keep $dir/ca.key off the lab host once the certificates are made)"
fi

if [ ! -e "$dir/server.pem" ]; then
  [ -e "$dir/ca.key" ] || { echo "mksecrets.sh: $dir/ca.key is needed to sign a new server.pem" >&2; exit 1; }
  san="DNS:localhost,IP:127.0.0.1"
  for n in "${names[@]}"; do
    if [[ $n =~ ^[0-9.]+$ || $n == *:* ]]; then san+=",IP:$n"; else san+=",DNS:$n"; fi
  done
  tmp=$(mktemp -d)
  trap 'rm -rf "$tmp"' EXIT
  printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature" \
    "extendedKeyUsage=serverAuth,clientAuth" "subjectAltName=$san" > "$tmp/ext"
  openssl req -new "${ec[@]}" -keyout "$dir/server.key" -out "$tmp/server.csr" -subj "/CN=adp-router" 2>/dev/null
  openssl x509 -req -in "$tmp/server.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
    -CAserial "$tmp/ca.srl" -out "$dir/server.pem" -days 825 -extfile "$tmp/ext" 2>/dev/null
  echo "made $dir/server.pem for $san"
fi

touch "$dir/users.txt"
template=$(grep -v "^//" "$here/node.json5.in")  # its comments name the placeholders
for u in "${users[@]}"; do
  pw=$(sed -n "s/^$u://p" "$dir/users.txt" | head -n 1)
  if [ -z "$pw" ]; then
    pw=$(openssl rand -hex 24)
    printf '%s:%s\n' "$u" "$pw" >> "$dir/users.txt"
    echo "added user $u to $dir/users.txt"
  fi
  if [ ! -e "$dir/$u.json5" ]; then
    t=${template//@DIR@/"$dir"}
    t=${t//@USER@/"$u"}
    printf '%s\n' "// Zenoh client settings of user $u, made by mksecrets.sh: keep private, it holds the password." \
      "${t//@PASSWORD@/"$pw"}" > "$dir/$u.json5"
    echo "made $dir/$u.json5"
  fi
done

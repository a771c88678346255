#!/usr/bin/env bash
# deploy/certs.sh OUTDIR NAME...
#
# Makes the certificates of an operating room's Zenoh network with openssl:
#   OUTDIR/ca.pem, OUTDIR/ca.key        the site's own certificate authority (made once:
#                                       an existing CA in OUTDIR is reused, so that
#                                       adding a tracker later signs with the same CA)
#   OUTDIR/NAME.pem, OUTDIR/NAME.key    one certificate per NAME, common name (CN) = NAME
#
# The router's access control (deploy/zenoh/router.json5) grants rights by CN, so NAME
# is the identity: router, kf-service, tracker-cam0, ui-nav, recorder, prometheus...
# Every certificate has a subjectAltName DNS:NAME (so that a client can check a server
# it reaches by that name, e.g. Prometheus scraping https://kf-service:9464). The one
# named `router` also gets DNS:localhost and IP:127.0.0.1, plus every name in
# ROUTER_SANS (space-separated; an IPv4/IPv6 address becomes an IP SAN, anything else a
# DNS SAN): the clients check that the router's certificate names the host in their
# endpoint (verify_name_on_connect).
#
# An existing NAME.pem is kept, never overwritten (delete NAME.pem and NAME.key to
# re-issue). Keys are EC P-256, written with mode 600; ca.key signs every certificate
# of the site: keep it off the operating-room hosts once the certificates are made.
#
# Environment: ROUTER_SANS (above), DAYS (validity of new certificates, default 825),
# CA_DAYS (of a new CA, default 3650), CA_NAME (the CA's CN, default "kf-service site CA").
# Exit status: 0 done, 2 bad arguments, 1 openssl failed.
set -euo pipefail

usage() {
    echo "usage: $0 OUTDIR NAME..." >&2
    echo "  e.g. $0 certs router kf-service tracker-cam0 ui-nav recorder" >&2
    exit 2
}

[ "$#" -ge 2 ] || usage
outdir=$1
shift
command -v openssl >/dev/null || { echo "$0: openssl is not installed" >&2; exit 1; }

days=${DAYS:-825}
ca_days=${CA_DAYS:-3650}
ca_name=${CA_NAME:-kf-service site CA}
case "$days$ca_days" in *[!0-9]*) echo "$0: DAYS and CA_DAYS must be whole days" >&2; exit 2 ;; esac

for name in "$@"; do
    # The name becomes a file name, a CN and a DNS SAN: keep it to what all three allow.
    if ! [[ "$name" =~ ^[A-Za-z0-9][A-Za-z0-9.-]{0,62}$ ]]; then
        echo "$0: '$name': a name is 1-63 letters, digits, '.' or '-', starting with a letter or digit" >&2
        exit 2
    fi
    if [ "$name" = ca ]; then
        echo "$0: 'ca' is the authority's own file name; choose another NAME" >&2
        exit 2
    fi
done

mkdir -p "$outdir"
umask 077  # keys readable by their owner only
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

if [ -f "$outdir/ca.pem" ] && [ -f "$outdir/ca.key" ]; then
    echo "certs.sh: reusing the CA in $outdir/ca.pem"
elif [ -e "$outdir/ca.pem" ] || [ -e "$outdir/ca.key" ]; then
    echo "$0: $outdir has only one of ca.pem and ca.key: refusing to guess" >&2
    exit 1
else
    openssl ecparam -name prime256v1 -genkey -noout -out "$work/ca.key"
    openssl req -new -x509 -sha256 -key "$work/ca.key" -days "$ca_days" \
        -subj "/CN=$ca_name" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -addext "subjectKeyIdentifier=hash" \
        -out "$work/ca.pem"
    mv "$work/ca.key" "$outdir/ca.key"
    mv "$work/ca.pem" "$outdir/ca.pem"
    chmod 644 "$outdir/ca.pem"
    echo "certs.sh: made the CA $outdir/ca.pem (CN=$ca_name, $ca_days days)"
fi

san_entry() {
    # An address is an IP SAN; anything else a DNS SAN.
    if [[ "$1" =~ ^[0-9.]+$ || "$1" == *:* ]]; then echo "IP:$1"; else echo "DNS:$1"; fi
}

for name in "$@"; do
    if [ -e "$outdir/$name.pem" ]; then
        echo "certs.sh: keeping $outdir/$name.pem (delete it and $name.key to re-issue)"
        continue
    fi
    sans="DNS:$name"
    if [ "$name" = router ]; then
        sans="$sans,DNS:localhost,IP:127.0.0.1"
        for extra in ${ROUTER_SANS:-}; do
            sans="$sans,$(san_entry "$extra")"
        done
    fi
    # serverAuth and clientAuth: a router both accepts (server) and may connect to
    # another router (client); the service is a Zenoh client and serves its metrics
    # over TLS. Rights on the bus come from the CN and the ACL, not from these bits.
    cat >"$work/$name.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$sans
subjectKeyIdentifier=hash
authorityKeyIdentifier=keyid,issuer
EOF
    openssl ecparam -name prime256v1 -genkey -noout -out "$work/$name.ec"
    # PKCS#8, the key format every consumer here reads (rustls, Python ssl, Go)
    openssl pkcs8 -topk8 -nocrypt -in "$work/$name.ec" -out "$work/$name.key"
    openssl req -new -sha256 -key "$work/$name.key" -subj "/CN=$name" -out "$work/$name.csr"
    openssl x509 -req -sha256 -in "$work/$name.csr" -CA "$outdir/ca.pem" -CAkey "$outdir/ca.key" \
        -CAcreateserial -CAserial "$work/ca.srl" -days "$days" -extfile "$work/$name.ext" \
        -out "$work/$name.pem" 2>/dev/null
    openssl verify -CAfile "$outdir/ca.pem" "$work/$name.pem" >/dev/null
    mv "$work/$name.key" "$outdir/$name.key"
    mv "$work/$name.pem" "$outdir/$name.pem"
    chmod 644 "$outdir/$name.pem"
    echo "certs.sh: made $outdir/$name.pem (CN=$name, $sans, $days days)"
done

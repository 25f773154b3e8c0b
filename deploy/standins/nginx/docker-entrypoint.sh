#!/bin/sh
# The official nginx image's 15-local-resolvers.envsh and
# 20-envsubst-on-templates.sh, in little.
set -eu
if [ -z "${NGINX_LOCAL_RESOLVERS:-}" ]; then
    NGINX_LOCAL_RESOLVERS="$(awk 'BEGIN{ORS=" "} $1=="nameserver" {if ($2 ~ ":") print "[" $2 "]"; else print $2}' /etc/resolv.conf)"
    NGINX_LOCAL_RESOLVERS="${NGINX_LOCAL_RESOLVERS% }"
    export NGINX_LOCAL_RESOLVERS
fi
templates="${NGINX_ENVSUBST_TEMPLATE_DIR:-/etc/nginx/templates}"
suffix="${NGINX_ENVSUBST_TEMPLATE_SUFFIX:-.template}"
out="${NGINX_ENVSUBST_OUTPUT_DIR:-/etc/nginx/conf.d}"
if [ -d "$templates" ]; then
    # only variables that are defined are substituted, so nginx's own $vars survive
    defined="$(printf '${%s} ' $(env | cut -d= -f1))"
    for template in "$templates"/*"$suffix"; do
        [ -f "$template" ] || continue
        target="$out/$(basename "$template" "$suffix")"
        envsubst "$defined" <"$template" >"$target"
        echo "entrypoint: rendered $template to $target"
    done
fi
exec "$@"

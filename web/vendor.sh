#!/usr/bin/env bash
# Vendor the browser libraries of web/package-lock.json into service/api/static/vendor/.
#
#   web/vendor.sh            # npm ci (exact lock, no install scripts), copy dist files, write MANIFEST.json
#
# Refresh a library: `cd web && npm install --package-lock-only --ignore-scripts --save-exact
# NAME@VERSION`, run this script, commit web/ and the vendor folder (docs/VIEWER.md).
# The service never loads anything from a CDN; tests/test_viewer_vendor.py checks the files
# against MANIFEST.json.
set -euo pipefail
cd "$(dirname "$0")"
OUT=../service/api/static/vendor
npm ci --ignore-scripts --no-audit --no-fund --loglevel=error
rm -rf "$OUT" && mkdir -p "$OUT"

# package  source-file-in-node_modules/<package>  ->  vendor/<package>/<same relative path>
FILES=(
    "leaflet dist/leaflet.js dist/leaflet.css dist/images/layers.png dist/images/layers-2x.png
     dist/images/marker-icon.png dist/images/marker-icon-2x.png dist/images/marker-shadow.png
     LICENSE"
    "swagger-ui-dist swagger-ui-bundle.js swagger-ui.css favicon-32x32.png LICENSE"
    "redoc bundles/redoc.standalone.js LICENSE"
)
for entry in "${FILES[@]}"; do
    read -r -a parts <<<"$(echo $entry)"
    pkg=${parts[0]}
    for f in "${parts[@]:1}"; do
        dest="$OUT/$pkg/${f#dist/}"
        mkdir -p "$(dirname "$dest")"
        cp "node_modules/$pkg/$f" "$dest"
    done
done

# Patches (recorded in MANIFEST.json): ReDoc's side menu draws its logo from
# https://cdn.redoc.ly/redoc/logo-mini.svg; a data: URL makes the <img> fail locally and hide.
REDOC_LOGO=https://cdn.redoc.ly/redoc/logo-mini.svg
REDOC_JS="$OUT/redoc/bundles/redoc.standalone.js"
grep -q "$REDOC_LOGO" "$REDOC_JS" || { echo "vendor.sh: ReDoc logo URL not found: update the patch" >&2; exit 1; }
sed -i "s#$REDOC_LOGO#data:,#g" "$REDOC_JS"
declare -A PATCHED=(
    [redoc]="bundles/redoc.standalone.js: the logo URL $REDOC_LOGO replaced by data:, (no request to a CDN)"
)

# MANIFEST.json: each package's version and lock integrity, each file's sha256
{
    echo '{'
    echo '  "generated_by": "web/vendor.sh",'
    echo '  "packages": {'
    first=1
    for entry in "${FILES[@]}"; do
        read -r -a parts <<<"$(echo $entry)"
        pkg=${parts[0]}
        version=$(jq -r .version "node_modules/$pkg/package.json")
        license=$(jq -r '.license // "see LICENSE"' "node_modules/$pkg/package.json")
        integrity=$(jq -r --arg p "node_modules/$pkg" '.packages[$p].integrity' package-lock.json)
        [ $first = 1 ] || echo '    },'
        first=0
        printf '    "%s": {\n      "version": "%s",\n      "license": "%s",\n      "integrity": "%s",\n      "patched": %s,\n      "files": {\n' \
            "$pkg" "$version" "$license" "$integrity" "$(jq -n --arg p "${PATCHED[$pkg]:-}" 'if $p == "" then null else $p end')"
        (cd "$OUT" && find "$pkg" -type f | LC_ALL=C sort | while read -r f; do
            printf '        "%s": "%s",\n' "$f" "$(sha256sum "$f" | cut -d' ' -f1)"
        done) | sed '$ s/,$//'
        echo '      }'
    done
    echo '    }'
    echo '  }'
    echo '}'
} >"$OUT/MANIFEST.json"
jq -e . "$OUT/MANIFEST.json" >/dev/null
echo "vendored into $(cd "$OUT" && pwd):" >&2
du -sh "$OUT"/* >&2

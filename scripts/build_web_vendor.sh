#!/usr/bin/env bash
# Rebuild the web page's vendored front-end files from the npm registry (run rarely; the output is
# committed, so neither the service nor its tests need npm):
#   service/static/vendor/three-viewer.min.js  three.js 0.187.0 (MIT): what scripts/three-entry.js names
#                                              (renderer, camera, GLTFLoader, OrbitControls), one ES module
#   service/static/vendor/THREE-LICENSE        three.js' licence
#   service/static/swagger/                    swagger-ui-dist 5.35.0 (Apache-2.0): the /docs page's files
set -euo pipefail
cd "$(dirname "$0")/.."
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
(cd "$work" && npm init -y >/dev/null && npm install --silent --no-audit --no-fund \
    three@0.187.0 swagger-ui-dist@5.35.0 esbuild@0.28.2)
mkdir -p service/static/vendor service/static/swagger
cp scripts/three-entry.js "$work/"  # built where its imports resolve
"$work/node_modules/.bin/esbuild" "$work/three-entry.js" --bundle --minify --format=esm --legal-comments=eof \
    --target=es2020 --log-level=warning --outfile=service/static/vendor/three-viewer.min.js
cp "$work/node_modules/three/LICENSE" service/static/vendor/THREE-LICENSE
for f in swagger-ui-bundle.js swagger-ui.css favicon-32x32.png LICENSE NOTICE; do
    cp "$work/node_modules/swagger-ui-dist/$f" service/static/swagger/
done
echo "three $(node -p "require('$work/node_modules/three/package.json').version"), swagger-ui-dist" \
     "$(node -p "require('$work/node_modules/swagger-ui-dist/package.json').version")" > service/static/vendor/VERSIONS
ls -la service/static/vendor service/static/swagger

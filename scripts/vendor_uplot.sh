#!/usr/bin/env bash
# Refresh the vendored uPlot (the web dashboard's charts) in tva_ros/data/web/vendor from npm:
#   bash scripts/vendor_uplot.sh [VERSION]     (default: the version vendored now)
# The page must work offline (no CDN), so the library is package data, with its MIT licence.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
vendor=tva_ros/data/web/vendor
current="$(head -c 200 "$vendor/uPlot.iife.min.js" | sed -n 's/.*uPlot (v\([0-9.]*\)).*/\1/p')"
version="${1:-$current}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
npm install --prefix "$tmp" --no-audit --no-fund --no-package-lock --loglevel=error "uplot@$version" >/dev/null
cp "$tmp/node_modules/uplot/dist/uPlot.iife.min.js" "$tmp/node_modules/uplot/dist/uPlot.min.css" "$vendor/"
cp "$tmp/node_modules/uplot/LICENSE" "$vendor/uPlot.LICENSE"
echo "vendored uPlot $version into $vendor"

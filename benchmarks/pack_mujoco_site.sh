#!/usr/bin/env bash
# A small site-packages of the pinned mujoco / mujoco-mjx wheels for a GPU machine without them, whose copy of
# this tree has a size limit (the wheels alone are 33 MiB, this tree 32 MiB):
#   bash benchmarks/pack_mujoco_site.sh WHEELDIR OUT.tar.xz      (WHEELDIR: mujoco, mujoco_mjx, trimesh wheels)
#   there: mkdir -p /tmp/site && tar xJf OUT.tar.xz -C /tmp/site && export PYTHONPATH=/tmp/site:$PWD
# Unpacks the wheels and leaves out what MJX on the GPU never imports here (mujoco.experimental, the C
# headers, the Filament renderer and the viewer, MJX's test data and tests): about 5 MB compressed. MJX on an
# H200 imports it (benchmarks.retrain ran from it).
set -eu
wheels=$1; out=$2
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
for w in "$wheels"/*.whl; do python3 -m zipfile -e "$w" "$tmp"; done
rm -rf "$tmp"/mujoco/experimental "$tmp"/mujoco/include "$tmp"/mujoco/_render_filament* "$tmp"/mujoco/mjrf.py \
  "$tmp"/mujoco/_simulate* "$tmp"/mujoco/mjx/test_data "$tmp"/mujoco/mjx/integration_test
find "$tmp" -name "*_test.py" -delete
tar cJf "$out" -C "$tmp" .
ls -l "$out"

#!/usr/bin/env bash
# Pack the `warp` extra (warp-lang 1.20.1; MJX runs the MuJoCo Warp copy it ships) for the device
# tool, whose calls carry at most 64 MiB: warp-lang's wheel is 150 MB, so it travels in three calls.
#
#   bash benchmarks/warp_parts.sh          # here, in the repo root: writes .wp0/ .wp1/ .wp2/
#
# The wheel is unpacked, its CPU compiler `warp/bin/warp-clang.so` left out (Warp loads it only
# if present; the GPU needs only warp.so), re-packed as tar.xz (86.5 MB) and split into 21 MB
# parts. A path that one call carries is removed from the device machine when the next call does
# not name it, so each call copies its parts to /tmp there (kept while the machine stays warm:
# chain the calls at once, the machine goes back after 30 s idle; NOTES 2026-12-24f):
#   call 1, carry [".whl", ".wp0"]: the usual `pip install ... --target /tmp/site .whl/*.whl`,
#           then `mkdir -p /tmp/wparts && cp .wp0/* /tmp/wparts/`
#   call 2, carry [".wp1"]: `cp .wp1/* /tmp/wparts/`
#   call 3, carry [".wp2"]: `cp .wp2/wpart.* /tmp/wparts/ && cat /tmp/wparts/wpart.* | xz -d |
#           tar x -C /tmp/site`,
#           then run with PYTHONPATH=/tmp/site:$PWD (e.g. `benchmarks.env_throughput --warp`).
# The first Warp run on a fresh machine compiles its CUDA kernels (~4 min for push_t in
# 2026-12-24f; cached in ~/.cache/warp while the machine lives).
set -euo pipefail
cd "$(dirname "$0")/.."
for d in .wp0 .wp1 .wp2; do
    grep -qx "/$d/" .git/info/exclude 2>/dev/null || echo "/$d/" >> .git/info/exclude
done
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
    --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    -d "$tmp/whl" warp-lang==1.20.1
mkdir "$tmp/x"
(cd "$tmp/x" && python3 -m zipfile -e "$tmp"/whl/warp_lang-*.whl .)
(cd "$tmp/x" && tar cf - --exclude=warp/bin/warp-clang.so . | xz -T0 -6 > "$tmp/warp.tar.xz")
split -b 21000000 -d -a 2 "$tmp/warp.tar.xz" "$tmp/wpart."
n=$(ls "$tmp"/wpart.* | wc -l)
if [ "$n" -ne 5 ]; then
    echo "expected 5 parts of 21 MB, got $n: rebalance .wp0 / .wp1 / .wp2 below" >&2
    exit 1
fi
rm -rf .wp0 .wp1 .wp2 && mkdir .wp0 .wp1 .wp2
cp "$tmp/wpart.00" .wp0/
cp "$tmp/wpart.01" "$tmp/wpart.02" .wp1/
cp "$tmp/wpart.03" "$tmp/wpart.04" .wp2/
du -sh .wp0 .wp1 .wp2

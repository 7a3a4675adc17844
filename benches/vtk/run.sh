#!/usr/bin/env bash
# shellmarch vs VTK, side by side in one run. Usage: benches/vtk/run.sh [SIZE] [ELEMENTS]
# Env: SHELLMARCH (binary), WORK (scratch, default /tmp/vtkcmp), THREADS (default 2),
#      ORDER (shellmarch-first | vtk-first), EXTRA (more compare.py flags, e.g. "--tag pass3").
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"; root="$(cd "$here/../.." && pwd)"
size="${1:-512}"; elements="${2:-1010000}"      # 1010000 requested -> 1,019,142 generated
work="${WORK:-/tmp/vtkcmp}"; threads="${THREADS:-2}"
bin="${SHELLMARCH:-$root/target/release/shellmarch}"
python3 -c 'import vtk, OpenEXR, PIL, numpy' 2>/dev/null || pip install vtk OpenEXR pillow numpy
[ -x "$bin" ] || (cd "$root" && cargo build --release -p shellmarch)
mkdir -p "$work"
mesh="$work/lander_$elements.vtu"
[ -f "$mesh" ] || "$bin" generate lander --elements "$elements" --clusters 1 -o "$mesh"
export LP_NUM_THREADS="$threads"          # llvmpipe (projected tets rasterize on the CPU)
export RAYON_NUM_THREADS="$threads"       # shellmarch
export OMP_NUM_THREADS="$threads"
echo "load before: $(cat /proc/loadavg)" | tee "$here/load_${size}_${ORDER:-shellmarch-first}.txt"
python3 "$here/compare.py" --mesh "$mesh" --size "$size" --threads "$threads" \
  --shellmarch "$bin" ${ORDER:+--order "$ORDER"} ${EXTRA:-} --work "$work/work_$size" --out "$here" 2> >(tee "$work/compare_$size.log" >&2) \
  | tee "$here/table_${size}_${ORDER:-shellmarch-first}.md"
echo "load after: $(cat /proc/loadavg)" | tee -a "$here/load_${size}_${ORDER:-shellmarch-first}.txt"

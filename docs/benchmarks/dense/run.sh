#!/bin/bash
# Direct 3D coarse simulations of an aligned row of 4 crowded cells (issue 12 item 5), uniform spacing,
# footprints as the crowded model makes them: r = min(10, s / 2.1), scaled hemispheres
cd /work/wt-calc
for s in 15 21 30; do
  r=$(python3 -c "print(min(10.0, $s / 2.1))")
  nice -n 5 /work/main/.venv/bin/python -m cli simulate --dim 3 --mesh coarse --shape custom \
    --cell-footprint-radius-um $r --cell-height-um $r --cells 0,0 $s,0 $((2*s)),0 $((3*s)),0 --json \
    > /work/family/dense/row4_s$s.json 2> /work/family/dense/row4_s$s.log
  echo "done s=$s $(date)" >> /work/family/dense/progress
done

#!/bin/bash
# Session 13 (lead): CV folds 2-4 of the two-seed ensemble of the shipped recipe (S1200); the seeds of a fold in parallel.
cd /work/main
fit() { TRIAL_SEED=$2 nice -n 19 /work/cvenv/bin/python docs/benchmarks/segmentation_session9/trial.py S1200_fold${1}_seed${2} fold$1 '{"steps": 1200}' > /tmp/seg13cv/fit_f${1}_s${2}.log 2>&1; }
ens() { nice -n 19 /work/cvenv/bin/python docs/benchmarks/segmentation_session12_lead/ensemble.py /tmp/seg9/fits /tmp/seg13cv/ens_fold$1.csv S1200_fold${1}_seed0,S1200_fold${1}_seed1 > /tmp/seg13cv/ens_f$1.log 2>&1; }
running() { pgrep -f "trial.py S1200_fold$1_seed$2 " > /dev/null; }
while running 2 0; do sleep 10; done
fit 3 0 & p30=$!
while running 2 1; do sleep 10; done
ens 2 & pe2=$!
fit 3 1; wait $p30
fit 4 0 & p40=$!
ens 3; fit 4 1; wait $p40 $pe2
ens 4
echo done > /tmp/seg13cv/DONE

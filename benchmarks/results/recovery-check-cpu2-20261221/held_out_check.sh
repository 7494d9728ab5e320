#!/bin/bash
# held-out check: kill a CLI run at a random point, damage the newest checkpoint, rerun
OUT=$1; shift
FLAGS="--task point_mass --algo sac --steps 30000 --warmup-steps 200 --hidden-sizes 16,16 --batch-size 32 --epochs-per-chunk 3 --seeds 2 --checkpoint-every 0"
rm -rf $OUT
mqes-jax train $FLAGS --out $OUT --no-progress > $OUT.first.log 2>&1 &
PID=$!
until [ "$(ls $OUT/checkpoints 2>/dev/null | grep -vc tmp)" -ge 2 ]; do sleep 0.2; done
DELAY=$(python -c "import random; print(round(random.uniform(0, 6), 2))")
sleep $DELAY
kill -9 $PID; wait $PID 2>/dev/null
echo "killed pid $PID ${DELAY}s after its second checkpoint; checkpoints: $(ls $OUT/checkpoints | tr '\n' ' ')"
NEWEST=$(ls $OUT/checkpoints | grep -v tmp | sort -n | tail -1)
for f in $OUT/checkpoints/$NEWEST/state/ocdbt.process_0/d/*; do head -c $(stat -c %s $f) /dev/urandom > $f; done
echo "damaged: $OUT/checkpoints/$NEWEST/state/ocdbt.process_0/d/* ($(ls $OUT/checkpoints/$NEWEST/state/ocdbt.process_0/d | wc -l) files)"
echo "\$ mqes-jax train $FLAGS --out $OUT $*"
mqes-jax train $FLAGS --out $OUT "$@" > $OUT.second.log 2>&1
echo "exit code $?"

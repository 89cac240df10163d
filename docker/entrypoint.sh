#!/bin/sh
# Reward-service container entrypoint: makes sure the models volume holds a model, then runs the
# command (python -m services.reward ...).
#
# When $FLOWDANCE_MODEL_DIR has no flow_encoder.onnx / music_encoder.onnx (a fresh clone, an empty
# volume), $FLOWDANCE_BOOTSTRAP says what to put there:
#   untrained (default)  export the `small` config with random weights: the service works end to
#                        end in seconds, but its rewards mean nothing; for trying the plumbing.
#   train                synthesise a small dance corpus, extract its flow, train the `small`
#                        model for $FLOWDANCE_BOOTSTRAP_STEPS steps (default 300; minutes on a
#                        GPU) and export it.
#   none                 do nothing: the service then refuses to start and says why.
# A model already in the volume is always used as it is.
set -eu

MODEL_DIR="${FLOWDANCE_MODEL_DIR:-/models}"
BOOTSTRAP="${FLOWDANCE_BOOTSTRAP:-untrained}"
WORK="${FLOWDANCE_BOOTSTRAP_WORK:-${MODEL_DIR}/.bootstrap}"

if [ -f "$MODEL_DIR/flow_encoder.onnx" ] && [ -f "$MODEL_DIR/music_encoder.onnx" ]; then
    echo "entrypoint: serving the model in $MODEL_DIR"
else
    case "$BOOTSTRAP" in
    untrained)
        echo "entrypoint: no model in $MODEL_DIR; exporting an UNTRAINED small model (random weights," \
             "rewards are meaningless; set FLOWDANCE_BOOTSTRAP=train or put a real export there)"
        python -m dance.reward.export --config small --untrained --out "$MODEL_DIR"
        ;;
    train)
        steps="${FLOWDANCE_BOOTSTRAP_STEPS:-300}"
        echo "entrypoint: no model in $MODEL_DIR; training a small model for $steps steps under $WORK"
        python -m dance.data.synth --out "$WORK/corpus" --songs 6 --dancers 2 --seconds 12 --size 96
        python -m dance.data.extract --corpus "$WORK/corpus" --out "$WORK/store"
        python -m dance.reward.train --data "$WORK/store" --config small --steps "$steps" --out "$WORK/run"
        python -m dance.reward.export --checkpoint "$WORK/run/last.pt" --out "$MODEL_DIR"
        ;;
    none)
        echo "entrypoint: no model in $MODEL_DIR and FLOWDANCE_BOOTSTRAP=none"
        ;;
    *)
        echo "entrypoint: FLOWDANCE_BOOTSTRAP must be untrained, train or none, got '$BOOTSTRAP'" >&2
        exit 2
        ;;
    esac
fi

exec "$@"

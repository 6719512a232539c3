#!/usr/bin/env bash
# Benchmarks on two checkouts of the project, the sides alternating command by command, so a
# change in machine load falls on both (these machines vary several-fold from day to day).
#
#   experiments/benchmarks/before_after.sh BEFORE_TREE AFTER_TREE OUT COMMANDS_FILE
#
# COMMANDS_FILE: one benchmark a line, `NAME COMMAND...` (run from each tree's root with that
# tree on PYTHONPATH; blank lines and lines starting with # are skipped; `EXTRA_PATH=DIR NAME ...`
# adds DIR to PYTHONPATH, e.g. the authors' code's dependencies). Writes OUT/NAME_before.txt and
# OUT/NAME_after.txt (each ending with the command's exit status) and OUT/log.txt (start times and
# the load average of each run). Ratios are read from within one output (a benchmark times the
# reference and ours in the same run); before/after compares those ratios.
set -uo pipefail
if [ $# -ne 4 ]; then
    echo "usage: $0 BEFORE_TREE AFTER_TREE OUT COMMANDS_FILE" >&2
    exit 2
fi
before=$(cd "$1" && pwd) after=$(cd "$2" && pwd) out=$3 commands=$4
mkdir -p "$out"
while read -r line; do
    case "$line" in ''|'#'*) continue ;; esac
    extra=""
    if [[ $line == EXTRA_PATH=* ]]; then
        extra=${line%% *}; extra=${extra#EXTRA_PATH=}; line=${line#* }
    fi
    name=${line%% *} cmd=${line#* }
    for side in before after; do
        dir=$before; [ $side = after ] && dir=$after
        echo "== $name $side $(date +%T) load $(cut -d' ' -f1 /proc/loadavg)" >> "$out/log.txt"
        (cd "$dir" && PYTHONPATH="$dir${extra:+:$extra}" timeout 900 bash -c "$cmd" \
            > "$out/${name}_${side}.txt" 2>&1; echo "rc $?" >> "$out/${name}_${side}.txt") < /dev/null
    done
done < "$commands"
echo "done $(date +%T)" >> "$out/log.txt"

#!/usr/bin/env bash
# Regenerates every committed drive in vcan_fixtures/ (`make fixtures`).
# Deterministic: the same canspoofd gives byte-identical files, so a diff after
# running this means the simulator changed. Each PREFIX.json records its own
# full command line as well.
set -euo pipefail
cd "$(dirname "$0")/.."
CANSPOOFD=${CANSPOOFD:-.venv/bin/canspoofd}
PROFILE=dbc/demo.toml
OUT=vcan_fixtures
sim() { "$CANSPOOFD" simulate --profile "$PROFILE" --duration 150 "$@"; }

# Clean drives: no alarm expected.
sim --out "$OUT/clean_urban"   --scenario urban   --seed 1
sim --out "$OUT/clean_highway" --scenario highway --seed 2

# The paper's attack, on the same drive as clean_urban: at the first turn after
# 60 s the car turns right and the spoofed GPS turns left.
sim --out "$OUT/attack_turn"   --scenario urban --seed 1 --attack turn   --attack-start 60

# Spoofing that starts at 60 s and lasts to the end of the drive.
sim --out "$OUT/attack_jump"   --scenario urban --seed 9 --attack jump   --attack-start 60 --jump-m 50
# 3 m/s: within what the paper's 15 m rule sees behind its re-anchoring lag; the
# slow drifts are the scenario matrix's (canspoofd evaluate --matrix).
sim --out "$OUT/attack_drift"  --scenario urban --seed 4 --attack drift  --attack-start 60 --drift-mps 3
sim --out "$OUT/attack_freeze" --scenario urban --seed 5 --attack freeze --attack-start 60
sim --out "$OUT/attack_delay"  --scenario urban --seed 6 --attack delay  --attack-start 60 --delay-s 5

# Not spoofing: the receiver loses its fix for 30 s from 60 s (no-fix sentences).
sim --out "$OUT/dropout_30s"   --scenario urban --seed 7 --attack dropout --attack-start 60 --dropout-s 30

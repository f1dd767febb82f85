#!/bin/sh
# Run ParScale's public tutorial heatTransferBed_paScal (Debian's liggghts-doc) coupled to
# a parscale server, with the changes docs/liggghts.md describes (LIGGGHTS-PUBLIC's
# constant radii, a shorter loop) and the scene of its pascal/ JSON files:
#
#   liggghts-tutorial.sh [LOOPS [DIR]]     # default 300 loops of 'run 10' (0.03 s), ./heatTransferBed_paScal
#
# Environment: PARSCALE_PORT (default 5557), PARSCALE_TUTORIALS (liggghts-doc's folder).
# The image of docker/Dockerfile.liggghts runs it as its entry point.
set -eu
LOOPS=${1:-300}
DIR=${2:-$PWD/heatTransferBed_paScal}
PORT=${PARSCALE_PORT:-5557}
TUTORIALS=${PARSCALE_TUTORIALS:-/usr/share/doc/liggghts/examples/LIGGGHTS/Tutorials_public}
SERVER=tcp://127.0.0.1:$PORT

rm -rf "$DIR"
cp -r "$TUTORIALS/ParScale/heatTransferBed_paScal" "$DIR"
mkdir -p "$DIR/post"
cd "$DIR"
for text in "radius gaussian number 0.008 2.5e-3" "radius gaussian number 0.002 0.1e-3" \
    "variable a loop 8000" "couple/pascal"; do
    grep -q "$text" in.liggghts || { echo "the tutorial no longer has '$text'" >&2; exit 2; }
done
sed -i -e 's/radius gaussian number 0.008 2.5e-3/radius constant 0.008/' \
    -e 's/radius gaussian number 0.002 0.1e-3/radius constant 0.002/' \
    -e "s/variable a loop 8000/variable a loop $LOOPS/" in.liggghts

# pascal/in.pascal nGridPoints and settings/model_*.json (docs/liggghts.md has the table)
cat > scene.toml <<EOF
[grid]
nodes = 10
[material]
density = 1000.0
heat_capacity = 3920.0
conductivity = 2.0
[boundary]
T_fluid = 350.0
h_fluid = 1500.0
[solver]
integrator = "exact"
EOF

parscale serve --scene scene.toml --bind "$SERVER" > server.log 2>&1 &
SERVER_PID=$!
trap 'kill "$SERVER_PID" 2>/dev/null || true' EXIT
parscale ping --server "$SERVER" --timeout 30 > /dev/null
# LIGGGHTS' thermalCapacity 10 differs from the JSON's 3920; with its thermalConductivity
# 0 (no contact heat) LIGGGHTS' m c_p enters nothing, so the mismatch is allowed
parscale liggghts in.liggghts --server "$SERVER" --out coupled --allow-material-mismatch
echo "results: $DIR/coupled/results.npz, dumps: $DIR/post/"

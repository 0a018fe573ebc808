#!/usr/bin/env bash
# The stressed campaign: the mini campaign's packings (jobs/mini, same packing keys and
# seeds, so the same packings bit for bit) in the stressed limit, the exact steady state
# of m u'' + Gamma u' + K u = F^R with K the full Hessian (prestress kept), the small-B
# limit of eq. 1: 7 sizes from N = 1000 to 64000 (8 packings up to N = 16000, 2 at
# 32000 and 2 at 64000), each with K's lowest modes (200 at N = 1000), moduli, and
# exact samples of the Stokes and normal models (the normal model by the dense Lyapunov
# solve up to N = 500, the reduced Lyapunov method above it, reduced_tol = 0.3); then
# the summary, the figures and the report, overlaid on the paper's model where its
# summary exists.
#
# Launch:   make stressed-campaign     (or: bash jobs/stressed/campaign.sh [OUT])
#           Run make mini-campaign first (into out/mini) to overlay the paper's model
#           on the same packings; OVERLAY=PATH names another summary, OVERLAY= none.
# Cost:     58 minutes of wall time on a 2-core, 24 GiB machine for the default SIZES (44
#           packings; docs/campaign-stressed.md), most of it the two N = 64000 jobs
#           (about 10 GiB each at their 512 modes of K, side by side).
# Resume:   run it again: finished jobs are skipped, unfinished ones resume
#           (granmpi run --resume), and the summary is rebuilt.
# Settings: those of jobs/mini/campaign.sh, which this runs (PARALLEL, RANKS, SIZES):
#           JOBS=jobs/stressed, NAME=stressed (files stressed_N<size>_s<seed>.h5,
#           report campaign-stressed.md).
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT=${1:-out/stressed}
export JOBS=${JOBS:-jobs/stressed} NAME=${NAME:-stressed}
export SIZES=${SIZES:-"64000:2 32000:2 16000:8 8000:8 4000:8 2000:8 1000:8"}
export OVERLAY=${OVERLAY-out/mini/summary.h5}
exec bash jobs/mini/campaign.sh "$OUT"

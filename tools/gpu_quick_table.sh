#!/usr/bin/env bash
# One device call: Table I at the quick scale (3 seeds per head, vmapped in one job each) on a GPU, and its
# labelled variants, as far as the call's time goes.
#   device run:  [PARTS="..."] bash tools/gpu_quick_table.sh [TOTAL_S]      (carry: carry/site.tar.xz or .whl)
# Parts (PARTS, default "main lwp_softmax rp_tool q_paper"), in the order given, each with its own timeout (what
# is left of TOTAL_S, default 560); work directories under /tmp/quick_table/<part>, so a part cut off by its
# timeout resumes from its last checkpoint in a later call on the same warm machine:
#   main        experiments.table1 --preset=quick: RP-Dense (+ SFP-Dense read out), ToolFlowNet, SFP-Single,
#               LWP-Dense (the paper's readings; the preset's observation, the depth camera)
#   lwp_softmax LWP-Dense with softmax-normalised weights (head_options.weighting=softmax)
#   rp_tool     RP-Dense (+ SFP-Dense) supervised and read out on tool points only (dense_points=tool)
#   q_paper     RP-Dense with the paper's optimiser values at the quick scale (lr 1e-4 constant, dropout 0.5),
#               the validation check of the quick preset's own values
#   fps_fixed   RP-Dense (+ SFP-Dense) with the FPS start fixed at index 0, the pivot (backbone fps_start=fixed)
#   cam_rp, cam_flow, cam_sfp_single, cam_lwp
#               the main table's heads, one part each, with data.observation=camera set explicitly (the quick
#               preset's own observation now; the variants above run on it too),
#               all in /tmp/quick_table/camera (one demo dataset; `experiments.table1 --assemble` tabulates them)
# Every finished part's work directories come back without their checkpoints (config, summary, metrics,
# dataset record) in runs.tgz, with the logs in logs.tgz.
set -u
TOTAL=${1:-560}
. "$(dirname "$0")/gpu_common.sh"
R=/tmp/quick_table
left() { echo $(( TOTAL - SECONDS - 25 )); }
q="--preset=quick --seeds=3"
pack() {
  (cd "$R" && find . \( -name summary.json -o -name metrics.jsonl -o -name config.json -o -name dataset.json \
     -o -name table1.md \) -print0 | tar czf "$OUT/runs.tgz" --null -T -) 2>/dev/null
  tar czf "$OUT/logs.tgz" -C "$OUT" $(cd "$OUT" && ls *.log gpu.txt 2>/dev/null)
}
run_part() {  # run_part NAME WORKDIR ARGS...
  local name=$1 wd=$2; shift 2
  local t; t=$(left)
  if [ "$t" -lt 60 ]; then echo "[$name] skipped: ${t}s left"; return; fi
  part "$name" "$t" python -m experiments.table1 $q --workdir="$R/$wd" --results="$R/$wd/res" "$@"
  grep -h "^|\|wrote\|error\|compiled\|final\|collected\|epoch .*/" "$OUT/$name.log" | cut -c1-200 | tail -20
  pack
}
cam="--set=data.observation=camera"
for p in ${PARTS:-main lwp_softmax rp_tool q_paper}; do
  case $p in
    main)        run_part main main --heads=rp_dense,sfp_dense,flow,sfp_single,lwp_dense ;;
    lwp_softmax) run_part lwp_softmax lwp_softmax --heads=lwp_dense --set=head_options.weighting=softmax ;;
    rp_tool)     run_part rp_tool rp_tool --heads=rp_dense,sfp_dense --set=head_options.dense_points=tool ;;
    q_paper)     run_part q_paper q_paper --heads=rp_dense,sfp_dense --set=lr=1e-4 --set=lr_schedule=constant \
                   --set=backbone_overrides.dropout=0.5 ;;
    fps_fixed)   run_part fps_fixed fps_fixed --heads=rp_dense,sfp_dense --set=backbone_overrides.fps_start=fixed ;;
    cam_rp)      run_part cam_rp camera --heads=rp_dense,sfp_dense $cam ;;
    cam_flow)    run_part cam_flow camera --heads=flow $cam ;;
    cam_sfp_single) run_part cam_sfp_single camera --heads=sfp_single $cam ;;
    cam_lwp)     run_part cam_lwp camera --heads=lwp_dense $cam ;;
    *) echo "unknown part $p" >&2; exit 2 ;;
  esac
done
pack
ls -la "$OUT"

# The `part` function of tools/gpu_check.sh (sourced by it; tests/test_gpu_check.py runs it alone):
#   part NAME TIMEOUT_S COMMAND...
# runs COMMAND with a time limit, its output into $OUT/NAME.txt, and appends "NAME rc=N seconds=S" to
# $OUT/status.txt; a failure sets FAILED=1 and prints the output's last lines.
part() {  # part NAME TIMEOUT_S COMMAND...
  local name="$1" limit="$2"; shift 2
  local t0=$(date +%s) note=""
  timeout "$limit" "$@" > "$OUT/$name.txt" 2>&1
  local rc=$?
  # torchrun's launcher takes a free port and closes it before its workers bind it: a process
  # beside it (another torchrun, a test run in parallel) can take it first. That is a clash on the
  # machine, not a failure of the part: it gets one more try, said in its status line.
  if [ "$rc" -ne 0 ] && grep -q "Address already in use" "$OUT/$name.txt"; then
    mv "$OUT/$name.txt" "$OUT/$name.first-try.txt"
    note=" (second try: the first hit a port clash, $name.first-try.txt)"
    timeout "$limit" "$@" > "$OUT/$name.txt" 2>&1
    rc=$?
  fi
  echo "$name rc=$rc seconds=$(( $(date +%s) - t0 ))$note" | tee -a "$OUT/status.txt"
  if [ "$rc" -ne 0 ]; then
    FAILED=1
    echo "--- the last lines of $OUT/$name.txt:"
    tail -n 20 "$OUT/$name.txt"
    echo "---"
  fi
}

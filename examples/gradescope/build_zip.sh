#!/usr/bin/env bash
# Builds autograder.zip for Gradescope from this kit's checkout and an assignment file:
#   examples/gradescope/build_zip.sh A.json [OUT.zip]
# The zip holds setup.sh, run_autograder, assignment.json and kit/ (the committed kit without its
# transcripts, adapters and results, which grading does not read).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
kit=$(cd "$here/../.." && pwd)
assignment=$(cd "$(dirname "$1")" && pwd)/$(basename "$1")
out=$(cd "$(dirname "${2:-autograder.zip}")" && pwd)/$(basename "${2:-autograder.zip}")
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cp "$here/setup.sh" "$here/run_autograder" "$work/"
cp "$assignment" "$work/assignment.json"
git -C "$kit" archive --format=tar --prefix=kit/ HEAD -- . ':!data/transcripts' ':!adapters' ':!results' \
  | tar -x -C "$work"
(cd "$work" && rm -f "$out" && python3 -m zipfile -c "$out" setup.sh run_autograder assignment.json kit)
echo "$out"

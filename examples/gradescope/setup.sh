#!/usr/bin/env bash
# Gradescope runs this once, as root, when it builds the autograder's image: it installs the kit for
# grading (numpy and rapidfuzz, no llama-cpp-python and no compiler) from the copy in the zip.
set -euo pipefail
SOURCE=${AUTOGRADER_ROOT:-/autograder}/source
apt-get install -y -qq python3 python3-venv >/dev/null
python3 -m venv "${AUTOGRADER_ROOT:-/autograder}/venv"
"${AUTOGRADER_ROOT:-/autograder}/venv/bin/python" -m pip install --quiet -e "$SOURCE/kit"

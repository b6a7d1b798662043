#!/usr/bin/env bash
# Everything the test suite needs on a fresh Debian machine: the speech synthesizers whose
# phone timings make training labels, Chromium for the browser test, and the Python packages.
set -euo pipefail
need=()
command -v flite >/dev/null || need+=(flite)
command -v festival >/dev/null || need+=(festival)
[ -d /usr/share/festival/voices/english/kal_diphone ] || need+=(festvox-kallpc16k)
[ -d /usr/share/festival/voices/english/ked_diphone ] || need+=(festvox-kdlpc16k)
[ -d /usr/share/festival/voices/us/cmu_us_slt_arctic_hts ] || need+=(festvox-us-slt-hts)
# Festival's voices of other languages (other speakers, one a boy) for the festival-foreign engine.
for v in italian/lp_diphone:festvox-italp16k italian/pc_diphone:festvox-itapc16k \
         czech/czech_dita:festvox-czech-dita czech/czech_krb:festvox-czech-krb \
         czech/czech_machac:festvox-czech-machac czech/czech_ph:festvox-czech-ph \
         finnish/suo_fi_lj_diphone:festvox-suopuhe-lj finnish/hy_fi_mv_diphone:festvox-suopuhe-mv; do
  [ -d "/usr/share/festival/voices/${v%%:*}" ] || need+=("${v##*:}")
done
command -v espeak-ng >/dev/null || need+=(espeak-ng)
ldconfig -p | grep -q libespeak-ng.so.1 || need+=(libespeak-ng1)
command -v chromium >/dev/null || need+=(chromium)
command -v chromedriver >/dev/null || need+=(chromium-driver)
ldconfig -p | grep -q libportaudio.so.2 || need+=(libportaudio2)
# tests/test_server_redis.py starts its own redis-server on a free port (serve --redis).
command -v redis-server >/dev/null || need+=(redis-server)
if [ ${#need[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}"
fi
# torch 2.13.0 is the CPU build on this machine's disk; any other version pulls a CUDA build.
python -m pip install -q -e '.[train,test]'

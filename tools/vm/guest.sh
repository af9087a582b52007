#!/bin/sh
# Stage 2 of the throw-away VM of tools/vcan-vm.sh: PID 1 after switch_root.
#
# The root is the host's / (read-only, 9p) under a tmpfs overlay: every write here is
# lost at power-off, except into /ssmp-results (the writable 9p share), where this
# script leaves junit.xml, guest-times and rc (pytest's exit status). It sets up vcan0
# (modules already loaded by the initramfs), then runs pytest on tests/socketcan with
# the host's virtual environment, unchanged, and powers the VM off at once through
# QEMU's isa-debug-exit port.
R=/ssmp-results
PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
export PATH

uptime_s() { cut -d' ' -f1 /proc/uptime; }

finish() {
    echo "$1" >"$R/rc.tmp" && mv "$R/rc.tmp" "$R/rc"
    sync
    # isa-debug-exit at 0xf4: QEMU exits with status (value << 1) | 1 at once.
    printf '\000' | dd of=/dev/port bs=1 seek=244 count=1 conv=notrunc 2>/dev/null
    sleep 2
    echo o >/proc/sysrq-trigger
    sleep 10
    exit "$1"
}

booted=$(uptime_s)
# /tmp stays the overlay's (writable, in the tmpfs upper layer): a tmpfs on it would hide
# a checkout that lives under the host's /tmp, as CI's fresh clones may.
mount -t tmpfs -o mode=0755 tmpfs /run
mkdir -p /dev/shm /dev/pts
mount -t tmpfs -o mode=1777 tmpfs /dev/shm
mount -t devpts devpts /dev/pts

# shellcheck disable=SC1091
. "$R/job.env" || finish 98 # SSMP_REPO, SSMP_VENV, SSMP_HOME
hostname ssmp-vm
ip link set lo up
# Under TCG a reader can fall far behind: 8 MiB socket buffers keep frames from being dropped.
echo 8388608 >/proc/sys/net/core/rmem_default
echo 8388608 >/proc/sys/net/core/rmem_max
# MTU 72: vcan0 carries CAN FD frames too (the fd frame set, tests/socketcan)
if ! { ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 && ip link set up vcan0; }; then
    echo "ssmp-vm: cannot create vcan0"
    finish 97
fi
echo "ssmp-vm: vcan0 up after $(uptime_s) s of guest uptime; running pytest in $SSMP_REPO"

set --
if [ -f "$R/pytest.args" ]; then
    while IFS= read -r a; do set -- "$@" "$a"; done <"$R/pytest.args"
fi
cd "$SSMP_REPO" || finish 96
started=$(uptime_s)
env -i PATH="$SSMP_VENV/bin:$PATH" HOME="$SSMP_HOME" TMPDIR=/tmp LANG=C.UTF-8 \
    PYTHONUNBUFFERED=1 MPLBACKEND=Agg SSMP_IN_VM=1 \
    "$SSMP_VENV/bin/python" -m pytest -p no:cacheprovider -p no:hypothesispytest --color=no \
    --basetemp=/tmp/pytest \
    --junitxml="$R/junit.xml" -o junit_logging=system-out -v -v -rs "$@" tests/socketcan
rc=$?
ended=$(uptime_s)
printf 'boot_s=%s\npytest_s=%s\nuptime_s=%s\n' "$booted" \
    "$(echo "$started $ended" | awk '{printf "%.1f", $2 - $1}')" "$ended" >"$R/guest-times"
finish "$rc"

#!/usr/bin/env bash
# shellcheck disable=SC2317 # most functions run through `timed NAME FUNC`, unseen by it
# Run tests/socketcan over real SocketCAN on vcan0: natively where the kernel has vcan,
# else inside a throw-away QEMU VM (Debian's stock kernel, software emulation).
#
#   bash tools/vcan-vm.sh [--auto | --native | --vm] [-- PYTEST_ARGS...]
#
# The VM shares the host's / read-only over 9p with a tmpfs overlay on top, so it runs
# this checkout's .venv unchanged; a second, writable 9p share brings junit.xml and
# pytest's exit status back. Nothing is written into the host's /boot or /lib/modules.
#
# Environment (all optional):
#   SSMP_VM_DIR      cache of the kernel and initramfs
#                    (default ${XDG_CACHE_HOME:-~/.cache}/ssmp-vcan-vm)
#   SSMP_VM_OUT      results: junit.xml, console.log, ... (default out/socketcan)
#   SSMP_VM_TIMEOUT  seconds QEMU may run before it is killed (default 600)
#   SSMP_VM_MEM      guest memory in MiB (default 1024)
#   SSMP_VM_CPUS     guest CPUs (default 2)
#   SSMP_VM_ACCEL    tcg (default) or kvm, where KVM boots a stock kernel
#   SSMP_VM_REFRESH  1: look up the current kernel package again, rebuild the cache
#   SSMP_VENV        virtual environment (default .venv of this checkout)
#
# Exit status: pytest's (0 all passed, 1 failures, ...); 99 when the set-up failed or
# the VM gave no result (the message says which step and why).
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)
HOME=${HOME:-$(getent passwd "$(id -u)" | cut -d: -f6)}
VENV=${SSMP_VENV:-$ROOT/.venv}
WORK=${SSMP_VM_DIR:-${XDG_CACHE_HOME:-$HOME/.cache}/ssmp-vcan-vm}
OUT=${SSMP_VM_OUT:-$ROOT/out/socketcan}
TIMEOUT=${SSMP_VM_TIMEOUT:-600}
MEM=${SSMP_VM_MEM:-1024}
CPUS=${SSMP_VM_CPUS:-2}
ACCEL=${SSMP_VM_ACCEL:-tcg}
CPU_MODEL=${SSMP_VM_CPU_MODEL:-max}
# The initramfs loads these and their dependencies (resolved with modprobe).
MODULES="virtio_pci 9pnet_virtio 9p overlay vcan can_raw"
NEED_FREE_MB=600 # the kernel .deb (~70 MB) unpacked (~400 MB), briefly
EXIT_SETUP=99

MODE=auto
PYTEST_ARGS=()
while (($#)); do
    case $1 in
    --auto | --native | --vm) MODE=${1#--} ;;
    --) shift; PYTEST_ARGS=("$@"); break ;;
    -h | --help) sed -n '3,/^set -euo/{/^set -euo/d;s/^# \{0,1\}//;p}' "$0"; exit 0 ;;
    *) echo "vcan-vm: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done

T_START=$EPOCHREALTIME
STEP_NAMES=()
STEP_TIMES=()
QEMU_PID=
APT_UPDATED=
CREATED_VCAN=
TMP_DIRS=()

say() { echo "vcan-vm: $*"; }
die() {
    echo "vcan-vm: error: $*" >&2
    ((${#STEP_NAMES[@]})) && report_times
    exit "$EXIT_SETUP"
}
elapsed() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.1f", b - a }'; }
# timed NAME CMD...: run a step, remember how long it took.
timed() {
    local name=$1 t0=$EPOCHREALTIME
    shift
    "$@"
    STEP_NAMES+=("$name")
    STEP_TIMES+=("$(elapsed "$t0" "$EPOCHREALTIME")")
}

cleanup() {
    if [[ -n $QEMU_PID ]] && kill -0 "$QEMU_PID" 2>/dev/null; then
        kill -TERM "$QEMU_PID" 2>/dev/null || true
    fi
    if [[ -n $CREATED_VCAN ]]; then
        ip link del dev vcan0 2>/dev/null || true
    fi
    if ((${#TMP_DIRS[@]})); then rm -rf "${TMP_DIRS[@]}"; fi
}
trap cleanup EXIT

check_venv() {
    [[ -x $VENV/bin/python ]] ||
        die "no virtual environment at $VENV: run \`make install\` first (or set SSMP_VENV)"
    "$VENV/bin/python" -c 'import pytest, can, ssmp_ctrl' 2>/dev/null ||
        die "$VENV lacks pytest, python-can or ssmp_ctrl: run \`make install\`"
}

af_can_works() {
    "$VENV/bin/python" -c 'import socket
socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()' 2>/dev/null
}

# Native vcan0: already there, or created here (root, kernel with the vcan module).
native_possible() {
    if [[ -e /sys/class/net/vcan0 ]]; then
        af_can_works || modprobe can_raw 2>/dev/null || true
        af_can_works
        return
    fi
    ((EUID == 0)) || return 1
    modprobe vcan 2>/dev/null && modprobe can_raw 2>/dev/null || return 1
    af_can_works || return 1
    ip link add dev vcan0 type vcan 2>/dev/null || return 1
    CREATED_VCAN=1
    ip link set vcan0 mtu 72 2>/dev/null || true  # CAN FD too (the fd frame set)
    ip link set up vcan0
}

apt_update_once() {
    [[ -n $APT_UPDATED ]] && return
    say "apt-get update"
    apt-get update -q >"$OUT/apt-update.log" 2>&1 ||
        die "apt-get update failed (no network to the Debian archive?): see $OUT/apt-update.log"
    APT_UPDATED=1
}

is_static() { [[ -x $1 ]] && ! ldd "$1" >/dev/null 2>&1; }

# install_packages CMD:PKG...: install the packages of the commands that are missing.
install_packages() {
    local pair missing=() cmd pkg
    for pair in "$@"; do
        cmd=${pair%%:*} pkg=${pair#*:}
        if [[ $cmd == busybox-static ]]; then
            is_static /bin/busybox || missing+=("$pkg")
        elif ! command -v "$cmd" >/dev/null 2>&1 && [[ ! -x /usr/sbin/$cmd && ! -x /sbin/$cmd ]]; then
            missing+=("$pkg")
        fi
    done
    ((${#missing[@]})) || return 0
    say "installing ${missing[*]}"
    command -v apt-get >/dev/null ||
        die "missing packages ${missing[*]} and no apt-get on this machine: install them by hand"
    ((EUID == 0)) ||
        die "missing packages ${missing[*]}: run as root, or \`sudo apt-get install ${missing[*]}\`"
    apt_update_once
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${missing[@]}" \
        >"$OUT/apt-install.log" 2>&1 ||
        die "apt-get install ${missing[*]} failed: see $OUT/apt-install.log"
}

vm_packages() {
    install_packages qemu-system-x86_64:qemu-system-x86 busybox-static:busybox-static \
        cpio:cpio depmod:kmod modprobe:kmod candump:can-utils ip:iproute2 dpkg-deb:dpkg
}

# The kernel: Debian's current stock amd64 kernel, cached in $WORK/KVER/.
kernel() {
    local kdir
    if [[ -z ${SSMP_VM_REFRESH:-} && -f $WORK/kernel-version ]]; then
        KVER=$(<"$WORK/kernel-version")
        kdir=$WORK/$KVER
        if [[ -f $kdir/vmlinuz && -f $kdir/modules.order ]]; then
            say "kernel $KVER (cached in $kdir)"
            return
        fi
    fi
    command -v apt-get >/dev/null || die "no apt-get: cannot fetch Debian's kernel package"
    local pkg
    pkg=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/ { print $2; exit }')
    if [[ -z $pkg ]]; then
        apt_update_once
        pkg=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/ { print $2; exit }')
    fi
    [[ -n $pkg ]] || die "apt-cache finds no linux-image-amd64 (not Debian? no package lists?)"
    KVER=${pkg#linux-image-}
    kdir=$WORK/$KVER
    mkdir -p "$WORK" || die "cannot create $WORK"
    local free_mb
    free_mb=$(df -Pm "$WORK" | awk 'NR == 2 { print $4 }')
    ((free_mb >= NEED_FREE_MB)) ||
        die "no space: ${NEED_FREE_MB} MB needed in $WORK, ${free_mb} MB free (set SSMP_VM_DIR elsewhere)"
    local tmp
    tmp=$(mktemp -d "$WORK/download.XXXXXX")
    TMP_DIRS+=("$tmp")
    say "downloading $pkg"
    (cd "$tmp" && apt-get download -q -o APT::Sandbox::User=root "$pkg") >"$tmp/download.log" 2>&1 || {
        apt_update_once
        (cd "$tmp" && apt-get download -q -o APT::Sandbox::User=root "$pkg") >"$tmp/download.log" 2>&1 ||
            die "apt-get download $pkg failed: $(tail -n 1 "$tmp/download.log")"
    }
    dpkg -x "$tmp"/"$pkg"_*.deb "$tmp/root" || die "dpkg -x of $pkg failed (disk full?)"
    depmod -b "$tmp/root" "$KVER" || die "depmod -b $tmp/root $KVER failed"
    rm -rf "$kdir"
    mkdir -p "$kdir/modules"
    cp "$tmp/root/boot/vmlinuz-$KVER" "$kdir/vmlinuz" || die "no vmlinuz in $pkg"
    local m line ko
    for m in $MODULES; do
        modprobe -d "$tmp/root" -S "$KVER" --show-depends "$m" >"$tmp/deps" ||
            die "module $m not found in $pkg"
        while read -r line; do
            [[ $line == insmod* ]] || continue # "builtin ..." needs nothing
            ko=$(awk '{ print $2 }' <<<"$line")
            if ! grep -qx "${ko##*/}" "$kdir/modules.order" 2>/dev/null; then
                cp "$ko" "$kdir/modules/"
                echo "${ko##*/}" >>"$kdir/modules.order"
            fi
        done <"$tmp/deps"
    done
    rm -rf "$tmp"
    echo "$KVER" >"$WORK/kernel-version"
    say "kernel $KVER: $(wc -l <"$kdir/modules.order") modules kept in $kdir"
}

# The initramfs: static busybox, tools/vm/init, the modules; rebuilt when any changes.
initramfs() {
    local kdir=$WORK/$KVER stamp
    stamp=$(cat "$ROOT/tools/vm/init" /bin/busybox "$kdir/modules.order" | sha256sum | cut -c1-16)
    if [[ -f $kdir/initramfs.cpio.gz && $(cat "$kdir/initramfs.stamp" 2>/dev/null) == "$stamp" ]]; then
        say "initramfs (cached)"
        return
    fi
    local tmp
    tmp=$(mktemp -d "$WORK/initramfs.XXXXXX")
    TMP_DIRS+=("$tmp")
    mkdir -p "$tmp"/{bin,dev,proc,sys,lib/modules}
    cp /bin/busybox "$tmp/bin/busybox"
    ln -s busybox "$tmp/bin/sh"
    cp "$ROOT/tools/vm/init" "$tmp/init"
    chmod 755 "$tmp/init"
    cp "$kdir"/modules/*.ko "$tmp/lib/modules/"
    cp "$kdir/modules.order" "$tmp/modules.order"
    (cd "$tmp" && find . | cpio -o -H newc --quiet | gzip -1) >"$kdir/initramfs.cpio.gz.new" ||
        die "cannot build the initramfs (cpio, gzip; disk full?)"
    mv "$kdir/initramfs.cpio.gz.new" "$kdir/initramfs.cpio.gz"
    echo "$stamp" >"$kdir/initramfs.stamp"
    rm -rf "$tmp"
    say "initramfs built ($(du -k "$kdir/initramfs.cpio.gz" | cut -f1) KiB)"
}

# Byte-code of the checkout, compiled here where Python is fast (the guest's writes are
# lost at power-off, so it would compile them again at every boot, 30-80 times slower):
# the packages, and pytest's rewritten test modules (written by a collection).
bytecode() {
    (cd "$ROOT" && env -u PYTHONDONTWRITEBYTECODE "$VENV/bin/python" -m compileall -q -j 0 \
        ssmp_ctrl hil_sim drivers dbc tests >/dev/null &&
        env -u PYTHONDONTWRITEBYTECODE "$VENV/bin/python" -m pytest -p no:cacheprovider \
            --collect-only -q tests/socketcan >/dev/null) ||
        say "note: could not compile the byte-code beforehand (the guest will)"
}

QEMU_HWM_KB=0
QEMU_STATUS=
boot() {
    local kdir=$WORK/$KVER
    rm -f "$OUT"/{rc,rc.tmp,junit.xml,guest-times,console.log,job.env,pytest.args}
    {
        printf 'SSMP_REPO=%s\nSSMP_VENV=%s\nSSMP_HOME=%s\n' "$ROOT" "$VENV" "$HOME"
    } >"$OUT/job.env"
    if ((${#PYTEST_ARGS[@]})); then printf '%s\n' "${PYTEST_ARGS[@]}" >"$OUT/pytest.args"; fi
    # shellcheck disable=SC2054 # QEMU's option values contain commas
    local accel=(-accel tcg,thread=multi -cpu "$CPU_MODEL")
    if [[ $ACCEL == kvm ]]; then
        [[ -w /dev/kvm ]] || die "SSMP_VM_ACCEL=kvm, but no usable /dev/kvm here"
        accel=(-accel kvm -cpu host)
    elif [[ -e /dev/kvm ]]; then
        say "note: /dev/kvm is not used (a nested one can hang a stock kernel in its"
        say "      decompressor): TCG software emulation, slow; SSMP_VM_ACCEL=kvm to try it"
    else
        say "note: no KVM here: TCG software emulation, slow"
    fi
    say "booting QEMU ($ACCEL, $CPUS CPUs, $MEM MiB, time limit ${TIMEOUT}s); console below"
    echo "----- VM console -----"
    qemu-system-x86_64 "${accel[@]}" -smp "$CPUS" -m "$MEM" \
        -nodefaults -no-user-config -display none -no-reboot \
        -serial stdio -monitor none \
        -kernel "$kdir/vmlinuz" -initrd "$kdir/initramfs.cpio.gz" \
        -append "console=ttyS0 quiet loglevel=3 panic=1 ssmp.stage2=$ROOT/tools/vm/guest.sh" \
        -virtfs "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap" \
        -virtfs "local,path=$OUT,mount_tag=results,security_model=none,multidevs=remap" \
        -device isa-debug-exit,iobase=0xf4,iosize=0x04 \
        </dev/null > >(sed -u 's/\r$//' | tee "$OUT/console.log") 2>&1 &
    QEMU_PID=$!
    local t0=$SECONDS hwm
    while kill -0 "$QEMU_PID" 2>/dev/null; do
        hwm=$(awk '/^VmHWM:/ { print $2 }' "/proc/$QEMU_PID/status" 2>/dev/null || true)
        [[ -n $hwm ]] && ((hwm > QEMU_HWM_KB)) && QEMU_HWM_KB=$hwm
        if ((SECONDS - t0 > TIMEOUT)); then
            echo
            say "QEMU still running after ${TIMEOUT}s: killing it"
            kill -TERM "$QEMU_PID" 2>/dev/null || true
            sleep 5
            kill -KILL "$QEMU_PID" 2>/dev/null || true
            break
        fi
        sleep 1
    done
    QEMU_STATUS=0
    wait "$QEMU_PID" || QEMU_STATUS=$?
    QEMU_PID=
    sleep 0.3 # let the console pipe drain
    echo "----- end of VM console -----"
}

native_run() {
    local rc=0
    rm -f "$OUT/junit.xml"
    (cd "$ROOT" && "$VENV/bin/python" -m pytest -p no:cacheprovider --junitxml="$OUT/junit.xml" \
        -o junit_logging=system-out -v -v -rs "${PYTEST_ARGS[@]}" tests/socketcan) || rc=$?
    NATIVE_RC=$rc
}

# The counts from junit.xml; the last line is "socketcan: N passed, N failed, N skipped".
report_counts() {
    [[ -f $OUT/junit.xml ]] || {
        say "no junit.xml was written"
        return
    }
    "$VENV/bin/python" - "$OUT/junit.xml" <<'PY'
import sys
import xml.etree.ElementTree as ET

n = {"passed": 0, "failed": 0, "error": 0, "skipped": 0, "xfailed": 0}
names = {k: [] for k in n}
for case in ET.parse(sys.argv[1]).getroot().iter("testcase"):
    kinds = {child.tag: child for child in case}
    if "failure" in kinds:
        kind = "failed"
    elif "error" in kinds:
        kind = "error"
    elif "skipped" in kinds:
        xfail = kinds["skipped"].get("type") == "pytest.xfail"
        kind = "xfailed" if xfail else "skipped"
    else:
        kind = "passed"
    n[kind] += 1
    names[kind].append(case.get("name"))
for kind in ("failed", "error", "skipped", "xfailed"):
    for name in names[kind]:
        print(f"vcan-vm:   {kind}: {name}")
print(
    f"vcan-vm: {sum(n.values())} tests: {n['passed']} passed, {n['failed']} failed, "
    f"{n['error']} errors, {n['skipped']} skipped, {n['xfailed']} xfailed ({sys.argv[1]})"
)
print(
    f"socketcan: {n['passed']} passed, {n['failed'] + n['error']} failed, "
    f"{n['skipped'] + n['xfailed']} skipped"
)
PY
}

report_times() {
    local i
    say "step times (s):"
    for i in "${!STEP_NAMES[@]}"; do
        printf 'vcan-vm:   %-22s %6s\n' "${STEP_NAMES[$i]}" "${STEP_TIMES[$i]}"
    done
    printf 'vcan-vm:   %-22s %6s\n' total "$(elapsed "$T_START" "$EPOCHREALTIME")"
}

mkdir -p "$OUT" || die "cannot create $OUT"
OUT=$(cd "$OUT" && pwd -P)
check_venv

if [[ $MODE != vm ]] && native_possible; then
    say "vcan0 is available on this machine: running the tests natively"
    if ((EUID == 0)) && command -v apt-get >/dev/null; then
        timed packages install_packages candump:can-utils
    fi
    command -v candump >/dev/null || say "note: can-utils missing: its tests will be skipped"
    NATIVE_RC=0
    timed "pytest (native)" native_run
    report_times
    report_counts
    exit "$NATIVE_RC"
fi
[[ $MODE == native ]] && die "--native: no usable vcan0 here (modprobe vcan failed or not root)"

[[ $(uname -m) == x86_64 ]] || die "the VM route needs an x86_64 host (this is $(uname -m))"
say "no vcan in this kernel ($(uname -r)): running the tests in a VM"
timed packages vm_packages
timed kernel kernel
timed initramfs initramfs
timed bytecode bytecode
timed "VM boot + tests" boot

if [[ ! -f $OUT/rc ]]; then
    report_times
    if ((QEMU_STATUS == 124 || QEMU_STATUS == 137 || QEMU_STATUS == 143)); then
        die "the VM timed out after ${TIMEOUT}s without a result (SSMP_VM_TIMEOUT): see $OUT/console.log"
    fi
    die "the VM stopped without a result (QEMU exit status $QEMU_STATUS): see $OUT/console.log"
fi
RC=$(<"$OUT/rc")
if [[ -f $OUT/guest-times ]]; then
    # shellcheck disable=SC1091
    . "$OUT/guest-times"
    say "guest: booted to stage 2 in ${boot_s:-?} s of guest time; pytest took ${pytest_s:-?} s"
fi
say "QEMU peak resident memory: $((QEMU_HWM_KB / 1024)) MiB (guest RAM $MEM MiB)"
report_times
say "pytest exit status in the VM: $RC"
report_counts
exit "$RC"

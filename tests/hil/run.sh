#!/usr/bin/env bash
# Runs a command where a vcan interface exists, with vcan0 up (CAN FD MTU).
#
#   tests/hil/run.sh COMMAND [ARGS...]
#
# Where the kernel has vcan (a robot PC, an ordinary Linux CI) the command
# runs here. Where it has no CAN at all (these project machines), it runs in
# a throw-away VM: Debian's own kernel under qemu (TCG), the host's whole
# filesystem mounted over 9p, so the binaries built here run unchanged and
# what the command writes lands in the host's files. The command's exit
# status comes back. When neither works this fails and says what to
# install: it never skips.
set -euo pipefail

say() { printf 'tests/hil/run.sh: %s\n' "$*" >&2; }
[ "$#" -gt 0 ] || { say "usage: tests/hil/run.sh COMMAND [ARGS...]"; exit 2; }

up_vcan0() {
    ip link show vcan0 >/dev/null 2>&1 || ip link add dev vcan0 type vcan
    ip link set vcan0 mtu 72
    ip link set up vcan0
}

# On kernels before 6.5 a CPU whose softirq work piles up leaves it to
# ksoftirqd, a thread of normal priority: a SCHED_FIFO loop that keeps the
# CPU busy then holds up the delivery of the very frames it sends. A
# real-time system gives ksoftirqd a priority above the loop's (tbacd's
# is 80); so does the VM, where TCG makes every CPU busy.
softirqs_first() {
    local comm
    for comm in /proc/[0-9]*/comm; do
        case $(cat "$comm" 2>/dev/null) in
        ksoftirqd/*)
            comm=${comm#/proc/}
            chrt -f -p 90 "${comm%/comm}" >/dev/null ||
                echo "tests/hil/run.sh: ksoftirqd (pid ${comm%/comm}) keeps its priority" >&2
            ;;
        esac
    done
}

# Installs Debian packages when we can (root, apt), else says what to
# install and fails.
install() {
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        say "installing $*"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
    else
        say "needed and not installed: $* (as root on Debian: apt-get install $*)"
        exit 1
    fi
}

# The tests capture the bus with candump, wherever they run.
command -v candump >/dev/null || install can-utils

# 1. This kernel has vcan: run here.
if ip link add dev tbacprobe0 type vcan 2>/dev/null; then
    ip link del tbacprobe0
    up_vcan0
    exec "$@"
fi

# 2. A VM (this kernel has no vcan). Packages first, where we can install them.
need=()
command -v qemu-system-x86_64 >/dev/null || need+=(qemu-system-x86)
ls /boot/vmlinuz-* >/dev/null 2>&1 || need+=(linux-image-amd64)
[ -x /bin/busybox ] && /bin/busybox --list | grep -qx insmod || need+=(busybox-static)
command -v modprobe >/dev/null || need+=(kmod)
command -v cpio >/dev/null || need+=(cpio)
command -v ip >/dev/null || need+=(iproute2)
if [ "${#need[@]}" -gt 0 ]; then
    install "${need[@]}"
fi

kernel=$(ls /boot/vmlinuz-* | sort -V | tail -n 1)
ver=${kernel#/boot/vmlinuz-}
work=$(mktemp -d /tmp/tbac-hil.XXXXXX)
trap 'rm -rf "$work"' EXIT

# The initramfs: busybox, the modules for virtio and 9p, and an init that
# mounts the host's / and runs the command in it.
root=$work/initramfs
mkdir -p "$root"/{bin,dev,proc,sys,mnt,modules}
cp /bin/busybox "$root/bin/busybox"
for tool in sh mount insmod chroot mkdir echo cat sleep; do ln -s busybox "$root/bin/$tool"; done
modules="virtio_ring virtio virtio_pci_modern_dev virtio_pci_legacy_dev virtio_pci netfs fscache 9pnet 9pnet_virtio 9p"
for m in $modules; do
    for f in $(modprobe -S "$ver" --show-depends "$m" | awk '/^insmod/ {print $2}'); do
        cp -n "$f" "$root/modules/" 2>/dev/null || true
    done
done
order=""
for m in $modules; do
    f=$(modprobe -S "$ver" --show-depends "$m" | awk '/^insmod/ {print $2}' | tail -n 1)
    [ -n "$f" ] && order="$order $(basename "$f")"
done
# CAN, and for the bus-failure tests (tests/hil_bus.rs) the traffic
# control that makes one identifier's sends fail with ENOBUFS: a prio
# qdisc, its basic filter and the CAN-id ematch (pfifo is built in).
can_modules=""
for m in can-dev vcan can can-raw can-bcm can-gw sch_prio cls_basic em_canid; do
    for f in $(modprobe -S "$ver" --show-depends "$m" | awk '/^insmod/ {print $2}'); do
        case " $can_modules " in *" $f "*) ;; *) can_modules="$can_modules $f" ;; esac
    done
done

cat >"$root/init" <<INIT
#!/bin/sh
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
for m in $order; do insmod /modules/\$m; done
mount -t 9p -o trans=virtio,version=9p2000.L,msize=262144 hostroot /mnt
mount -t proc proc /mnt/proc
mount -t sysfs sys /mnt/sys
mount -t devtmpfs dev /mnt/dev
# The tests' scratch files in the guest's memory, not over 9p.
mkdir -p /mnt/dev/shm
mount -t tmpfs tmpfs /mnt/dev/shm
# Pseudo-terminals, for the tests that drive a terminal (tmux).
mkdir -p /mnt/dev/pts
mount -t devpts -o ptmxmode=0666 devpts /mnt/dev/pts
for m in $can_modules; do chroot /mnt /sbin/insmod \$m 2>/dev/null; done
chroot /mnt /bin/bash "\$tbac_cmd"
echo \$? > /mnt\$tbac_status
echo o > /proc/sysrq-trigger
# init must outlive the power-off it asked for.
sleep 60
INIT
chmod +x "$root/init"
(cd "$root" && find . | cpio -o -H newc --quiet | gzip -1) >"$work/initramfs.gz"

# The command, run in the guest from this directory with this environment.
status=$work/status
echo 99 >"$status"
{
    echo "set -e"
    echo "export PATH=$(printf %q "$PATH") HOME=$(printf %q "${HOME:-/root}")"
    for v in CARGO_HOME RUSTUP_HOME CARGO_TARGET_DIR RUST_BACKTRACE CI; do
        [ -n "${!v:-}" ] && echo "export $v=$(printf %q "${!v}")"
    done
    echo "export TMPDIR=/dev/shm"
    echo "cd $(printf %q "$PWD")"
    declare -f up_vcan0 softirqs_first
    echo "up_vcan0"
    echo "softirqs_first"
    printf '%q ' "$@"
    echo
} >"$work/cmd.sh"

say "no vcan in this kernel: running in a qemu VM with $kernel"
qemu-system-x86_64 -accel tcg,thread=multi -cpu max -m 2048 -smp 2 -nographic -no-reboot \
    -kernel "$kernel" -initrd "$work/initramfs.gz" \
    -append "console=ttyS0 quiet panic=-1 tbac_cmd=$work/cmd.sh tbac_status=$status" \
    -virtfs local,path=/,mount_tag=hostroot,security_model=passthrough,multidevs=remap \
    -nic none </dev/null | grep --line-buffered -v -e 'SeaBIOS' -e 'Booting from ROM' -e 'sysrq: Power Off' || true
code=$(cat "$status")
if [ "$code" = 99 ]; then
    say "the VM did not run the command to the end"
    exit 1
fi
exit "$code"

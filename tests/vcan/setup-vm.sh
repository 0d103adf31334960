#!/usr/bin/env bash
# Prepare (idempotently) everything the vcan tier's throwaway VM needs:
#   - Debian packages: qemu-system-x86, busybox-static, cpio, can-utils
#     (can-utils is also needed on the host because the guest chroots into
#     the host's root filesystem, so the host's candump/cansend are the
#     guest's candump/cansend).
#   - A Debian kernel (vmlinuz) and a tiny busybox initramfs that carries the
#     virtio/9p and CAN modules plus tests/vcan/guest-init as /init.
#
# Everything is cached under $CANSPOOFD_VCAN_CACHE
# (default ${XDG_CACHE_HOME:-$HOME/.cache}/canspoofd/vcan-vm) so a warm run
# does no network access and no package work at all.
#
# Usage: tests/vcan/setup-vm.sh          # prints nothing on a warm cache
#        tests/vcan/setup-vm.sh --print  # also print the artefact paths
#
# Exit status: 0 when ready; non-zero (with a message) otherwise.
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
CACHE=${CANSPOOFD_VCAN_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/canspoofd/vcan-vm}
mkdir -p "$CACHE"

log() { echo "vcan setup: $*" >&2; }
die() { echo "vcan setup: ERROR: $*" >&2; exit 1; }

# Two concurrent runs (e.g. a developer and a hook) must not unpack into the
# same directory at once.
exec 9>"$CACHE/.lock"
flock 9

# --- apt ---------------------------------------------------------------------
# 'apt-get update' is slow and needs the network, so do it at most once per
# cache (a stamp file), and only when something actually has to be installed
# or downloaded.
apt_update_once() {
    [ -e "$CACHE/.apt-updated" ] && return 0
    log "apt-get update (once per cache)"
    DEBIAN_FRONTEND=noninteractive apt-get update -qq >&2 || die "apt-get update failed"
    touch "$CACHE/.apt-updated"
}

# kmod: depmod, because the kernel .deb ships no modules.dep (its postinst
# would generate it, but we never install it).
HOST_PKGS=(qemu-system-x86 busybox-static cpio can-utils kmod)
missing=()
for p in "${HOST_PKGS[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q '^install ok installed' || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    [ "$(id -u)" = 0 ] || die "missing packages (${missing[*]}) and not root; run: sudo apt-get install --no-install-recommends ${missing[*]}"
    apt_update_once
    log "installing ${missing[*]}"
    # --no-install-recommends: qemu's recommends pull in hundreds of MB of
    # GUI/firmware packages that a headless TCG guest never uses.
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >&2 \
        || die "apt-get install ${missing[*]} failed"
fi

# --- kernel ------------------------------------------------------------------
# Resolve the meta-package to the ONE exact image package it depends on.
# (A glob like linux-image-6.1.0-*-amd64 matches dozens of versions and
# downloads gigabytes.)
resolve_kernel_pkg() {
    apt-cache depends linux-image-amd64 2>/dev/null \
        | awk '/Depends: linux-image-[0-9]/ {print $2; exit}'
}
KPKG=$(resolve_kernel_pkg || true)
if [ -z "$KPKG" ]; then
    # The package lists may be missing/stale on a fresh machine.
    if [ -e "$CACHE/current" ]; then
        KPKG=$(cat "$CACHE/current")      # offline but already built: use it
    else
        apt_update_once
        KPKG=$(resolve_kernel_pkg) || true
    fi
fi
[ -n "$KPKG" ] || die "cannot resolve linux-image-amd64 to a kernel package"

KDIR="$CACHE/$KPKG"
# The initramfs depends on guest-init and on this script; rebuild when either
# changes, so editing guest-init takes effect on the next run.
RECIPE_HASH=$(cat "$HERE/guest-init" "$HERE/setup-vm.sh" | sha256sum | cut -c1-16)

if [ -s "$KDIR/vmlinuz" ] && [ -s "$KDIR/initramfs.gz" ] \
   && [ "$(cat "$KDIR/recipe" 2>/dev/null)" = "$RECIPE_HASH" ]; then
    echo "$KPKG" > "$CACHE/current"
    [ "${1:-}" = --print ] && echo "$KDIR/vmlinuz $KDIR/initramfs.gz"
    exit 0
fi

log "building VM image for $KPKG in $KDIR"
mkdir -p "$KDIR"
# kernel.ok marks a complete extraction; an interrupted one is redone.
if [ ! -e "$KDIR/kernel.ok" ]; then
    rm -rf "$KDIR"; mkdir -p "$KDIR"
    work=$(mktemp -d "$CACHE/unpack.XXXXXX")
    trap 'rm -rf "$work"' EXIT
    # apt-get download + dpkg -x: get the kernel's files without installing
    # a kernel on the host (we do not want to touch the host's boot setup).
    # Sandbox::User=root: _apt may not write into our private mktemp dir.
    ( cd "$work" && apt-get download -qq -o APT::Sandbox::User=root "$KPKG" >&2 ) || {
        apt_update_once
        ( cd "$work" && apt-get download -qq -o APT::Sandbox::User=root "$KPKG" >&2 ) || die "apt-get download $KPKG failed"
    }
    dpkg -x "$work"/"$KPKG"_*.deb "$work/root"
    kver=$(ls "$work/root/lib/modules" | head -n1)
    depmod -b "$work/root" "$kver" || die "depmod failed"
    cp "$work/root/boot/vmlinuz-$kver" "$KDIR/vmlinuz.tmp" && mv "$KDIR/vmlinuz.tmp" "$KDIR/vmlinuz"
    # Keep only the modules.* index files and the modules we need (a few MB)
    # instead of the whole ~400 MB tree.
    rm -rf "$KDIR/modules"; mkdir -p "$KDIR/modules/$kver"
    cp "$work/root/lib/modules/$kver"/modules.{dep,builtin,order} "$KDIR/modules/$kver/"
    src="$work/root/lib/modules/$kver"
    # Wanted modules; their dependencies come from modules.dep below.
    WANT="virtio_pci 9p 9pnet_virtio virtio_rng can can-raw can-dev vcan"
    # modules.dep lists, for each module, ALL its transitive dependencies in an
    # order that loads correctly when read back to front (that is how modprobe
    # uses it). Emit a de-duplicated load order for everything we want.
    : > "$KDIR/modules/$kver/load-order"
    for m in $WANT; do
        # module names use '-' and '_' interchangeably
        re=$(echo "$m" | sed 's/[-_]/[-_]/g')
        line=$(grep -E "/${re}\.ko(\.[a-z]+)?:" "$src/modules.dep" || true)
        if [ -z "$line" ]; then
            grep -qE "/${re}\.ko" "$src/modules.builtin" && continue   # built in
            die "module $m neither in modules.dep nor built in"
        fi
        mod=${line%%:*}; deps=${line#*:}
        for f in $(echo $deps | tr ' ' '\n' | tac) "$mod"; do
            grep -qxF "$f" "$KDIR/modules/$kver/load-order" || echo "$f" >> "$KDIR/modules/$kver/load-order"
        done
    done
    while read -r f; do
        mkdir -p "$KDIR/modules/$kver/$(dirname "$f")"
        case "$f" in
            # busybox insmod cannot decompress; store them plain.
            *.ko.xz)  xz -dc "$src/$f"   > "$KDIR/modules/$kver/${f%.xz}" ;;
            *.ko.zst) zstd -qdc "$src/$f" > "$KDIR/modules/$kver/${f%.zst}" ;;
            *.ko.gz)  gzip -dc "$src/$f" > "$KDIR/modules/$kver/${f%.gz}" ;;
            *)        cp "$src/$f" "$KDIR/modules/$kver/$f" ;;
        esac
    done < "$KDIR/modules/$kver/load-order"
    sed -i -E 's/\.ko\.(xz|zst|gz)$/.ko/' "$KDIR/modules/$kver/load-order"
    rm -rf "$work"; trap - EXIT
    touch "$KDIR/kernel.ok"
fi

# --- initramfs ---------------------------------------------------------------
# busybox-static (no shared libs to copy) + modules + /init. The root
# filesystem proper is the host's, mounted over 9p by /init.
kver=$(ls "$KDIR/modules" | head -n1)
ird=$(mktemp -d "$CACHE/initramfs.XXXXXX")
trap 'rm -rf "$ird"' EXIT
mkdir -p "$ird"/{bin,dev,proc,sys,mnt,lib/modules}
cp /bin/busybox "$ird/bin/busybox"
ln -s busybox "$ird/bin/sh"
cp -r "$KDIR/modules/$kver" "$ird/lib/modules/$kver"
install -m 0755 "$HERE/guest-init" "$ird/init"
( cd "$ird" && find . | cpio -o -H newc --quiet | gzip -1 ) > "$KDIR/initramfs.gz.tmp"
mv "$KDIR/initramfs.gz.tmp" "$KDIR/initramfs.gz"
rm -rf "$ird"; trap - EXIT
echo "$RECIPE_HASH" > "$KDIR/recipe"
echo "$KPKG" > "$CACHE/current"
# Old kernels' images are useless once the meta-package moved on.
for d in "$CACHE"/linux-image-*; do
    [ "$d" = "$KDIR" ] || rm -rf "$d"
done
log "ready: $(du -sh "$CACHE" | cut -f1) in $CACHE"
[ "${1:-}" = --print ] && echo "$KDIR/vmlinuz $KDIR/initramfs.gz"
exit 0

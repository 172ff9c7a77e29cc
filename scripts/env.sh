# Sourced by the scripts: the shared environment of builds and tests.
# A persistent target directory keeps repeated runs on one machine incremental.
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/surgmoe/target}"
# The wasm32 build uses Debian's toolchain (a different rustc), so it gets a directory of its own.
export SURGMOE_WASM_TARGET_DIR="${SURGMOE_WASM_TARGET_DIR:-$CARGO_TARGET_DIR/wasm32-web}"
export PATH="$HOME/.cargo/bin:$PATH"
# Python tools of the tests (the ur-rtde conformance peer) live outside the repository.
export SURGMOE_VENV="${SURGMOE_VENV:-$HOME/.cache/surgmoe/venv}"
# npm packages of the tests (axe-core, the accessibility rules the browser tests inject).
export SURGMOE_NPM="${SURGMOE_NPM:-$HOME/.cache/surgmoe/npm}"

# Runs Debian's cargo/rustc-web for wasm32 with the standard library built from rust-web-src.
wasm_cargo() {
    RUSTC_BOOTSTRAP=1 RUSTC=/usr/bin/rustc RUSTDOC=/usr/bin/rustdoc \
        CARGO_TARGET_DIR="$SURGMOE_WASM_TARGET_DIR" \
        /usr/bin/cargo "$@"
}

# Mesa's Vulkan driver (lavapipe, which renders the phantom on CPU machines) complains on every
# device it opens when the session has no runtime directory (headless machines, CI); a private
# one keeps the output clean.
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then
    export XDG_RUNTIME_DIR="${TMPDIR:-/tmp}/surgmoe-runtime-$(id -u)"
    mkdir -p -m 700 "$XDG_RUNTIME_DIR"
fi

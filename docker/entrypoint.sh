#!/bin/sh
# Entrypoint of the freespace image: `freespace "$@"`, after one look at the models folder.
#
# FREESPACE_MODELS may name a folder of model folders (each with a manifest.toml, as `freespace
# models install` writes them) or a folder holding the ONNX files themselves, as `freespace
# models install --from` takes them (pydnet_pp_indoor.onnx, deeplabv3_mnv2_ade20k.onnx,
# efficientnet_lite0_features.onnx). Files not imported yet (no model folder, or one older than
# the file) are imported into model folders beside them with `freespace models install --from DIR
# --models DIR --offline` (the first start takes about half a minute on 2 cores: graph edits,
# int8 twins, the realtime prior; a later one finds them imported and starts at once). The
# folder must then be writable by the container's user; a read-only one is refused with the
# command that imports it once. `freespace models …` itself runs unchanged. The folder is read
# from FREESPACE_MODELS only: name it there, not with --models.
set -eu
# FREESPACE_BIN: the binary (the image's; server/tests/deploy.rs points it at a stand-in).
bin="${FREESPACE_BIN:-/usr/local/bin/freespace}"
dir="${FREESPACE_MODELS:-}"
case "${1:-}" in
models) exec "$bin" "$@" ;;
esac
raw=""
if [ -n "$dir" ] && [ -d "$dir" ]; then
    # file:folder, as `models install --from` names them (labeller presets::shared).
    for pair in pydnet_pp_indoor.onnx:pydnet_indoor deeplabv3_mnv2_ade20k.onnx:deeplabv3_ade20k \
        efficientnet_lite0_features.onnx:efficientnet_lite0; do
        f="${pair%%:*}"
        m="$dir/${pair#*:}/manifest.toml"
        if [ -f "$dir/$f" ] && { [ ! -f "$m" ] || [ "$dir/$f" -nt "$m" ]; }; then
            raw="${raw:+$raw }$f"
        fi
    done
fi
if [ -n "$raw" ]; then
    if [ ! -w "$dir" ]; then
        echo "freespace: error: FREESPACE_MODELS=$dir holds ONNX files not imported yet ($raw) and user $(id -u) cannot write there; make the folder writable by uid $(id -u), or import them once with: docker run --rm --user \$(id -u):\$(id -g) -v /path/to/models:$dir freespace models install --from $dir --models $dir --offline" >&2
        exit 2
    fi
    echo "freespace-entrypoint: importing $raw into $dir: freespace models install --from $dir --models $dir --offline" >&2
    "$bin" models install --from "$dir" --models "$dir" --offline >&2
fi
exec "$bin" "$@"

"""The Triton kernel's machine code without a GPU: compiles `triton_source.plane_sums_kernel` for sm_90 (H100 /
H200) with Triton's own compiler and bundled ptxas, disassembles the cubin with the bundled nvdisasm, and counts
the instructions of its image loop per sample (one image at one output pixel) by kind.

    python benchmarks/sass_triton.py [--channels 3] [--tile 16x32] [--warps 4]

Static counts, not timings: they say how many issue slots and how many conversion-unit slots a sample needs
(on sm_90 a type conversion runs at 16 results per clock per SM, the float adds and multiplies at 128), which
bounds the kernel's time from below where it is not waiting on memory; bench_triton.py measures it.
"""

from __future__ import annotations

import argparse
import collections
import re
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

KINDS = {
    "conversion": ("I2F", "F2I", "FRND", "I2FP", "F2F"),
    "load": ("LDG", "LDS", "LDC", "ULDC"),
    "float": ("FADD", "FMUL", "FFMA", "FSETP", "FSEL", "FMNMX", "FSET"),
    "integer": ("IMAD", "IADD3", "LOP3", "LEA", "PRMT", "SHF", "ISETP", "IMNMX", "SEL", "MOV", "PLOP3"),
}
# Instructions of the conversion unit on sm_90 (I2FP, the integer-to-float form that runs beside the float units,
# is counted with the conversions above but listed apart).
SLOW = ("I2F.", "F2I", "FRND", "F2F")


def loop_body(sass: str) -> list[str]:
    """The instructions between the kernel's loop label and the branch back to it (the image loop)."""
    lines = sass.split("\n")
    for k, line in enumerate(lines):
        m = re.search(r"BRA `\((\.L_x_\d+)\)", line)
        if m and "@" in line:
            label = m.group(1)
            start = next((i for i, x in enumerate(lines[:k]) if x.startswith(label + ":")), None)
            if start is not None and start < k:
                return [x for x in lines[start:k + 1] if re.search(r"/\*[0-9a-f]{4}\*/", x)]
    raise SystemExit("no loop found in the disassembly")


def opcode(line: str) -> str:
    body = re.sub(r"^.*?\*/\s*", "", line)
    body = re.sub(r"^@!?U?P\w+\s+", "", body)
    return body.split()[0].rstrip(";")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--channels", type=int, default=3)
    p.add_argument("--tile", default="16x32")
    p.add_argument("--warps", type=int, default=4)
    args = p.parse_args(argv)
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource, compile

    from peeropt._integrate.triton_source import plane_sums_kernel

    nvdisasm = Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / "nvdisasm"
    th, tw = (int(x) for x in args.tile.split("x"))
    sig = {"src_ptr": "*i32", "maps_ptr": "*fp32", "hit_ptr": "*i32", "n": "i32", "width": "i32", "height": "i32",
           "view_width": "i32", "view_height": "i32", "k_layers": "i32", "out_ptr": "*fp32", "CHANNELS": "constexpr",
           "TH": "constexpr", "TW": "constexpr", "SHIFT": "constexpr", "BITCAST": "constexpr"}
    # Samples per loop step and thread: two images at the thread's share of the tile's pixels.
    per_step = 2 * th * tw / (32 * args.warps)
    print(f"# triton {triton.__version__}, sm_90, {args.channels} channels, tile {th}x{tw}, {args.warps} warps: "
          f"{per_step:.0f} samples per loop step and thread")
    print("| form | instructions / sample | conversion unit / sample | I2FP / sample | loads | float | integer |")
    print("|---|---|---|---|---|---|---|")
    for shift in (False, True):
        for bitcast in (False, True):
            src = ASTSource(fn=plane_sums_kernel, signature=sig, constexprs={
                "CHANNELS": args.channels, "TH": th, "TW": tw, "SHIFT": shift, "BITCAST": bitcast})
            out = compile(src, target=GPUTarget("cuda", 90, 32), options={"num_warps": args.warps, "num_stages": 3})
            with tempfile.NamedTemporaryFile(suffix=".cubin") as f:
                f.write(out.asm["cubin"])
                f.flush()
                sass = subprocess.run([str(nvdisasm), "-c", f.name], capture_output=True, text=True, check=True).stdout
            body = loop_body(sass)
            ops = collections.Counter(opcode(x) for x in body)
            slow = sum(1 for x in body if any(opcode(x).startswith(s) for s in SLOW))
            i2fp = sum(n for o, n in ops.items() if o.startswith("I2FP"))
            kind = {k: sum(n for o, n in ops.items() if o.split(".")[0] in v) for k, v in KINDS.items()}
            name = ("shift" if shift else "general") + (", bitcast bytes" if bitcast else "")
            print(f"| {name} | {len(body) / per_step:.1f} | {slow / per_step:.2f} | {i2fp / per_step:.2f} "
                  f"| {kind['load'] / per_step:.1f} | {kind['float'] / per_step:.1f} "
                  f"| {kind['integer'] / per_step:.1f} |")


if __name__ == "__main__":
    main()

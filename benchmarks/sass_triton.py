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
    """The lines between the kernel's loop label and the branch back to it (the image loop), labels included."""
    lines = sass.split("\n")
    for k, line in enumerate(lines):
        m = re.search(r"BRA `\((\.L_x_\d+)\)", line)
        if m and "@" in line:
            label = m.group(1)
            start = next((i for i, x in enumerate(lines[:k]) if x.startswith(label + ":")), None)
            if start is not None and start < k:
                return lines[start:k + 1]
    raise SystemExit("no loop found in the disassembly")


def fast_path(lines: list[str]) -> list[str]:
    """The loop's instructions on its shorter side of every if / else (`@P BRA La; <then>; BRA Lb; La: <else>;
    Lb:`): the whole-tile path of `TILE_TEST`, whose other side holds the per-pixel tests. `lines`: the loop's
    disassembly lines, labels included."""
    out, k = [], 0
    is_instr = lambda x: re.search(r"/\*[0-9a-f]{4}\*/", x) is not None  # noqa: E731
    while k < len(lines):
        m = re.search(r"@!?P\w+\s+BRA `\((\.L_x_\d+)\)", lines[k])
        if m:
            la = m.group(1)
            j = next((i for i in range(k + 1, len(lines)) if lines[i].startswith(la + ":")), None)
            jump = re.search(r"^\s*/\*[0-9a-f]{4}\*/\s+BRA `\((\.L_x_\d+)\)", lines[j - 1]) if j else None
            if jump:
                lb = jump.group(1)
                e = next((i for i in range(j + 1, len(lines)) if lines[i].startswith(lb + ":")), None)
                if e is not None:
                    then, other = lines[k + 1:j], lines[j + 1:e]
                    short = then if sum(map(is_instr, then)) <= sum(map(is_instr, other)) else other
                    out += [lines[k]] + short
                    k = e + 1
                    continue
        out.append(lines[k])
        k += 1
    return [x for x in out if is_instr(x)]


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

    from peeropt._integrate.triton_source import SIGNATURE, plane_sums_kernel

    nvdisasm = Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / "nvdisasm"
    th, tw = (int(x) for x in args.tile.split("x"))
    # Samples per loop step and thread: two images at the thread's share of the tile's pixels.
    per_step = 2 * th * tw / (32 * args.warps)
    print(f"# triton {triton.__version__}, sm_90, {args.channels} channels, tile {th}x{tw}, {args.warps} warps: "
          f"{per_step:.0f} samples per loop step and thread")
    print("| form | instructions / sample | conversion unit / sample | I2FP / sample | loads | float | integer |")
    print("|---|---|---|---|---|---|---|")
    forms = [(False, False, False), (False, True, False), (True, False, False), (True, True, False),
             (True, False, True), (True, True, True)]
    for shift, bitcast, tile_test in forms:
        src = ASTSource(fn=plane_sums_kernel, signature=SIGNATURE, constexprs={
            "CHANNELS": args.channels, "TH": th, "TW": tw, "SHIFT": shift, "BITCAST": bitcast,
            "TILE_TEST": tile_test})
        out = compile(src, target=GPUTarget("cuda", 90, 32), options={"num_warps": args.warps, "num_stages": 3})
        with tempfile.NamedTemporaryFile(suffix=".cubin") as f:
            f.write(out.asm["cubin"])
            f.flush()
            sass = subprocess.run([str(nvdisasm), "-c", f.name], capture_output=True, text=True, check=True).stdout
        lines = loop_body(sass)
        # With TILE_TEST the loop has two paths: count the whole-tile one (taken away from the images' edges).
        body = fast_path(lines) if tile_test else [x for x in lines if re.search(r"/\*[0-9a-f]{4}\*/", x)]
        ops = collections.Counter(opcode(x) for x in body)
        slow = sum(1 for x in body if any(opcode(x).startswith(s) for s in SLOW))
        i2fp = sum(n for o, n in ops.items() if o.startswith("I2FP"))
        kind = {k: sum(n for o, n in ops.items() if o.split(".")[0] in v) for k, v in KINDS.items()}
        name = (("shift" if shift else "general") + (", bitcast bytes" if bitcast else "")
                + (", whole-tile path" if tile_test else ""))
        print(f"| {name} | {len(body) / per_step:.1f} | {slow / per_step:.2f} | {i2fp / per_step:.2f} "
              f"| {kind['load'] / per_step:.1f} | {kind['float'] / per_step:.1f} "
              f"| {kind['integer'] / per_step:.1f} |")


if __name__ == "__main__":
    main()

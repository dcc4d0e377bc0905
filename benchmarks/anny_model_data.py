"""The shipped anny model data is what this machine builds: runs anny's own builder in a temp folder (empty anny cache,
empty freecloth cache; ~5 min of CPU on one core) and compares its bytes with the shipped file, unpacked.

Prints the build time, the sizes (raw, shipped xz) and both SHA-256s; exit 1 when they differ or nothing ships for the
installed anny version. `--write` (re)writes the shipped file and its SHA256SUMS line from the fresh build (for a new
anny version; commit the result), and copies anny's licence files beside it.
Run: .venv/bin/python benchmarks/anny_model_data.py [--write]   (or `make check-anny-data`)
"""

from __future__ import annotations

import argparse
import hashlib
import lzma
import os
import sys
import tempfile
import time
from pathlib import Path


def _licence_files() -> dict[str, Path]:
    """Shipped name -> anny's installed file: its Apache-2.0 licence and the MakeHuman (MPFB2) assets' CC0 one."""
    import importlib.metadata

    dist = importlib.metadata.distribution("anny")
    lic = next(Path(str(dist.locate_file(f))) for f in dist.files or [] if f.name == "LICENSE" and "licenses" in str(f))
    spec = importlib.util.find_spec("anny")
    assert spec is not None and spec.origin is not None
    return {
        "LICENSE-anny.txt": lic,
        "LICENSE-makehuman-assets.md": Path(spec.origin).parent / "data" / "mpfb2" / "LICENSE.md",
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--write", action="store_true", help="write the shipped file and SHA256SUMS from the fresh build")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="anny-model-data.") as tmp:
        os.environ["ANNY_CACHE_DIR"] = str(Path(tmp) / "anny")  # read when anny is first imported: nothing reused
        from pipeline.body import anny as body_anny
        from pipeline.io import atomic_write_bytes

        path = body_anny.model_data_path(Path(tmp) / "freecloth")
        path.parent.mkdir(parents=True)
        print(f"anny {body_anny.anny_version()}: building {path.name} in {tmp} (empty anny cache) ...", flush=True)
        t0, c0 = time.perf_counter(), time.process_time()
        body_anny._build_model_data(path)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        built = path.read_bytes()
        built_sha = hashlib.sha256(built).hexdigest()
        print(f"built in {wall:.0f} s wall, {cpu:.0f} s CPU: {len(built):,} bytes, sha256 {built_sha}")

        data_dir = body_anny.SHIPPED_DIR
        if args.write:
            xz = lzma.compress(built, preset=6)
            atomic_write_bytes(data_dir / f"{path.name}.xz", xz)
            sums = data_dir / "SHA256SUMS"
            old = sums.read_text().splitlines() if sums.exists() else []
            lines = sorted([*(ln for ln in old if not ln.endswith(path.name)), f"{built_sha}  {path.name}"])
            atomic_write_bytes(sums, "".join(f"{ln}\n" for ln in lines).encode())
            for name, src in _licence_files().items():
                atomic_write_bytes(data_dir / name, src.read_bytes())
            print(f"wrote {data_dir / (path.name + '.xz')} ({len(xz):,} bytes), SHA256SUMS, licence files")

        shipped = body_anny.shipped_model_data(path.name)
        if shipped is None:
            print(f"nothing ships for anny {body_anny.anny_version()} (shipped: {body_anny.shipped_versions()})")
            return 1
        xz_path, listed = shipped
        unpacked = lzma.decompress(xz_path.read_bytes())
        sha = hashlib.sha256(unpacked).hexdigest()
        print(f"shipped {xz_path.name}: {xz_path.stat().st_size:,} bytes xz, {len(unpacked):,} unpacked, sha256 {sha}")
        for name, src in _licence_files().items():
            same = (data_dir / name).exists() and (data_dir / name).read_bytes() == src.read_bytes()
            print(f"{name}: {'identical to' if same else 'DIFFERS from'} {src}")
        ok = unpacked == built and sha == listed
        print("shipped == fresh build: " + ("yes, byte-identical" if ok else "NO"))
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

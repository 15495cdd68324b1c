"""Regenerate ``fri_messages_pb2.py`` from ``fri_messages.proto`` with grpcio-tools' protoc.

    python -m common.fri.generate          # rewrite the committed module
    python -m common.fri.generate --check  # exit 1 if the committed module does not match the .proto

The generated module is committed so the stack needs only the ``protobuf`` runtime; a test regenerates it
(when grpcio-tools is installed) and asserts the two never drift apart.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTO = HERE / "fri_messages.proto"
MODULE = HERE / "fri_messages_pb2.py"
#: Prepended to protoc's output: generated code follows protoc's style, not the project's lint rules.
HEADER = "# ruff: noqa\n"


def generate() -> str:
    """The module text protoc generates from the .proto now, with the project's header line."""
    from grpc_tools import protoc  # test/dev dependency only

    with tempfile.TemporaryDirectory() as tmp:
        rc = protoc.main(["protoc", f"-I{HERE}", f"--python_out={tmp}", str(PROTO)])
        if rc != 0:
            raise RuntimeError(f"protoc failed on {PROTO} (exit {rc})")
        return HEADER + (Path(tmp) / "fri_messages_pb2.py").read_text(encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m common.fri.generate", description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only compare; exit 1 when the committed module differs")
    args = parser.parse_args(argv)
    text = generate()
    if args.check:
        same = MODULE.is_file() and MODULE.read_text(encoding="utf-8") == text
        print(f"{MODULE.name}: {'up to date' if same else 'differs from ' + PROTO.name}")
        return 0 if same else 1
    MODULE.write_text(text, encoding="utf-8")
    print(f"wrote {MODULE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

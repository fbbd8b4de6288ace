"""Regenerate usm_client/usm_pb2.py from proto/proto/usm/v1/usm.proto (checked in; a test fails
when it is stale):

    python python-client/generate_protos.py      (needs grpcio-tools, which bundles protoc)
"""

import pathlib
import shutil
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parent.parent
TARGET = ROOT / "python-client" / "usm_client" / "usm_pb2.py"


def generate(out: pathlib.Path) -> None:
    from grpc_tools import protoc

    with tempfile.TemporaryDirectory() as tmp:
        rc = protoc.main(["protoc", f"-I{ROOT / 'proto' / 'proto'}", f"--python_out={tmp}", str(ROOT / "proto/proto/usm/v1/usm.proto")])
        if rc != 0:
            raise SystemExit(f"protoc failed with {rc}")
        shutil.copy(pathlib.Path(tmp) / "usm" / "v1" / "usm_pb2.py", out)


if __name__ == "__main__":
    generate(pathlib.Path(sys.argv[1]) if len(sys.argv) > 1 else TARGET)
    print(f"wrote {TARGET}")

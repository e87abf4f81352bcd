"""``python -m protocol keygen --out DIR``: an Ed25519 key pair for an infra-node."""
import argparse
import sys
from pathlib import Path

from .auth import generate_keypair

parser = argparse.ArgumentParser(prog="python -m protocol")
sub = parser.add_subparsers(dest="command", required=True)
keygen = sub.add_parser("keygen", help="write DIR/infra.key (private) and DIR/infra.pub")
keygen.add_argument("--out", type=Path, required=True)
args = parser.parse_args()
try:
    private, public = generate_keypair(args.out)
except (FileExistsError, OSError) as e:
    sys.exit(f"error: {e}")
print(f"wrote {private} (keep it on the roadside unit) and {public} (give it to vehicles: --trust)")

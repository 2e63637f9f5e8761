"""Generated from proto/prefdist/v1 by tools/gen_proto.py; do not edit."""

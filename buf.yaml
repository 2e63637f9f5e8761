# buf (https://buf.build) configuration for the public API in proto/prefdist/v1.
# Lint from the repository root: npx --yes @bufbuild/buf@1.76.0 lint
# No rule is disabled: the files follow STANDARD and COMMENTS as they are.
version: v2
modules:
  - path: proto
lint:
  use:
    - STANDARD
    - COMMENTS

# buf configuration of the gRPC contract (https://buf.build/docs/configuration/v2/buf-yaml).
# `buf lint` applies the STANDARD rules; `buf breaking` compares against the previous commit of
# main (FILE: a published field, message or RPC never changes meaning or disappears).
version: v2
modules:
  - path: proto
lint:
  use:
    - STANDARD
breaking:
  use:
    - FILE

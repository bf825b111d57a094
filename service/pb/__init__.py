"""Generated gRPC stubs of ``proto/`` (not committed): ``python -m service.proto_gen`` builds them."""

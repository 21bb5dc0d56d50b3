"""The udp-edge tag wire protocol (spec, codec, C reference and test vectors)."""

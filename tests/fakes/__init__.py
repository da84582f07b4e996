"""Test doubles that behave like the hardware at its own level (registers, datagrams)."""

"""Fault proxies placed between a daemon and its simulator: serial, UDP and CAN (slcan) relays."""

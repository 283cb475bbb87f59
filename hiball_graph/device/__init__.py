"""Talking to the controller: the HBCP/1 protocol, transports (pyusb), the host session with its
fault handling, automatic exposure, and static capture (docs/controller_protocol.md)."""

"""The serial link between host and board (docs/protocol.md).

``crc`` CRC-16/CCITT-FALSE; ``framing`` frames (COBS, CRC, streaming decoder);
``messages`` the messages, codes, piece conversion, handshake check and bandwidth
budget; ``native`` builds of the C codec in ``firmware/src/link`` and its ctypes view.
"""

"""The serial link between host and board (docs/protocol.md).

``crc`` CRC-16/CCITT-FALSE; ``framing`` frames (COBS, CRC, streaming decoder);
``messages`` the messages, codes, piece conversion, handshake check and bandwidth
budget; ``native`` builds of the C codec in ``firmware/src/link`` and its ctypes view;
``transport`` reliable delivery without I/O (window, retransmission, credits);
``session`` the board session on a port; ``streamer`` streaming a move; ``telemetry``
recording the board's reports; ``errors`` the link's errors.
"""

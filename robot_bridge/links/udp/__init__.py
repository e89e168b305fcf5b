"""The ``udp`` link: our authenticated frames, bridge to robot (``docs/link-protocol.md``)."""

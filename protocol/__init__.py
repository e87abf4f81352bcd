"""The wire: message types, codec, validation, byte budget, Zenoh session and keys; and the plumbing
both node processes share around it (``process``). No torch here."""

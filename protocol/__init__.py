"""The wire: message types, codec, validation, byte budget, Zenoh session and keys. No torch here."""

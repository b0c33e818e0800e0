"""acoustic_channel_emulator package."""

"""The session recorder: every key of a session into MCAP files (see ``writer`` for the file layout)."""

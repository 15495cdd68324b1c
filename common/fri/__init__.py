"""KUKA FRI on the wire: the project's own proto2 schema (``fri_messages.proto``), its generated module and the
rules for reading and writing it (``wire``)."""

"""The ``.ksdb`` FlatBuffers schema (``ksdb.fbs``) and its flatc-generated Python code (``fb``)."""

from pathlib import Path

SCHEMA_PATH = Path(__file__).with_name("ksdb.fbs")
#: Bumped on any incompatible change of the schema or of the meaning of a field.
FORMAT_VERSION = 1
FILE_IDENTIFIER = b"KSDB"

"""The ground floor: plain data types, statistics, typed role calls and device handling
(``core.devices``) that every other package may import.

Nothing here imports from the rest of ``prefdist``, so any floor can use it (see
``tests/test_import_floors.py`` for the floors).
"""

"""The ground floor: plain data types, statistics and typed role calls that every other
package may import.

Nothing here imports from the rest of ``prefdist``, so any floor can use it (see
``tests/test_import_floors.py`` for the floors).
"""

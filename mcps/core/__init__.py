"""The foundation: keys, messages, Zenoh sessions and the node scaffold, compiled kernels, metrics and the
PK/PD maths shared by the patient and the controller. It imports nothing above it (devices, controller,
recorder, the application); `tests/test_layers.py` and the import-linter contract in pyproject.toml hold it so."""
__version__ = "0.1.0"

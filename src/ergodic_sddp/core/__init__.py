"""The lowest floor: argument checks, pytree dataclasses, atomic files and resource limits.

Imports nothing from the other subpackages."""

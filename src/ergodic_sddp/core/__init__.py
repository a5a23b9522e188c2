"""The lowest floor: helpers every other subpackage may import (no imports from them)."""

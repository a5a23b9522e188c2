"""Developer tools (``make docs``): not part of the installed package."""

"""Files: result folders (the store), problem files and their schema, user models, images,
the init template and sweep files."""

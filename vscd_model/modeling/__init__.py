"""VSCDNet's components, one file each; nothing here reads or writes files."""

"""The interactive brush editor: selection rules and the local server (the page comes next)."""

"""Writers of what engineers open: the Rerun recording and the HTML reports (no physics, no file I/O of their own:
they return bytes or text, the runner writes them)."""

"""The online catcher: one motion-capture sample in, one base command out, every tick."""

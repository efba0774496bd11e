"""Where the particles may be: the domain box, the obstacle shapes, the free set and its reflections."""

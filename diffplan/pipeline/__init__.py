"""Running stages through the cache: the stage registry, the cache, artifact files, size preflight, threads."""

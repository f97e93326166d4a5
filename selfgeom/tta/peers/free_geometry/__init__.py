"""Free-Geometry (peer TTA): its settings (:mod:`.config`) and its objective (:mod:`.objective`).

The package imports neither, so ``TTAConfig`` can import the settings alone."""

"""Collection: excitation, contact checks, sample merging, the collector, the noise hold."""

"""The embedded demo source: anny poses (walk cycle, random), procedural loose garments, GT scans."""

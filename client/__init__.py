"""parscale clients: the library a DEM code calls, the mock DEM and the LIGGGHTS driver."""

"""`reloc-import`: a rover's recording (a DLR S3LI sequence, any ROS 1 / ROS 2 bag, a folder of
images, scans and poses) into a map of metric submaps (docs/data_format.md), one stage per module;
`importer.import_map` runs them, `sources.SOURCES` names the kinds of input."""

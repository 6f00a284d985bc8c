"""Place recognition, the first stage of relocalization: global descriptors of every submap
keyframe in a FAISS index; a query image retrieves its top frames, collapsed to candidate submaps."""

"""The finger's shape and its meshes: box-built solids, the conforming mesher, imports."""

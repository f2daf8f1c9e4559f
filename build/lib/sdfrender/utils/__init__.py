"""What every stage uses: atomic writes, folder locks, checked option values, config-to-CLI options,
the LLVM backend check and the shipped files. Imports nothing else of sdfrender."""

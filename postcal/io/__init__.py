"""The file layer: reading and validating inputs, the output plan and the atomic writer."""

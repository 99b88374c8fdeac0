# The paper's settings: base.yaml and the dataset files as they are (the default on CUDA).
all: {}

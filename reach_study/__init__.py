"""The study of why people reach as they do (paper Sec. 5.1, 5.2.2.2), reproduced."""

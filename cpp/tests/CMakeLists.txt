# C++ unit tests, filled below

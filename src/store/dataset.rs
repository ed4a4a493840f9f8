//! The dataset folder as a whole: writing a complete dataset and opening one for reading.

"""Data formats shared by every stage: class table, tables, PLY, label maps, datasets, cameras."""

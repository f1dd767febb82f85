# Build the documentation; warnings are errors.
#   make -C docs html      -> docs/_build/html/index.html
#   make -C docs figures   -> docs/figures/*.png (needs matplotlib; commit the result)
SPHINXBUILD ?= sphinx-build
SPHINXOPTS  ?= -W --keep-going
BUILDDIR    ?= _build

.PHONY: html figures clean
html:
	$(SPHINXBUILD) $(SPHINXOPTS) -b html . $(BUILDDIR)/html

figures:
	python make_figures.py

clean:
	rm -rf $(BUILDDIR)

// Typesets the math that pymdownx.arithmatex (generic mode) leaves in the page:
// inline math as <span class="arithmatex">\( … \)</span>, display math as
// <div class="arithmatex">\[ … \]</div>.  KaTeX and its auto-render extension are
// shipped with the site (docs/assets/katex/), so nothing is fetched from the network.
// Only the arithmatex elements are searched, so a "$" elsewhere in a page is left alone.
(function () {
  "use strict";
  var options = {
    delimiters: [
      { left: "\\[", right: "\\]", display: true },
      { left: "\\(", right: "\\)", display: false }
    ],
    throwOnError: false,   // a formula KaTeX cannot parse is shown in red, with the error as its title
    strict: "warn"
  };

  function typeset(root) {
    root.querySelectorAll(".arithmatex").forEach(function (el) {
      renderMathInElement(el, options);
    });
  }

  if (typeof document$ !== "undefined") {
    document$.subscribe(function (doc) { typeset(doc.body || document.body); });  // Material's page observable
  } else if (document.readyState === "loading") {
    document.addEventListener("DOMContentLoaded", function () { typeset(document.body); });
  } else {
    typeset(document.body);
  }
})();

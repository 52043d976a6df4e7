// Chapter lists of the index page's supplementary videos: a click seeks the player beside it
// (the link itself opens the MP4 at that time, for readers without scripts).
(function () {
  document.querySelectorAll("ol.chapters[data-video]").forEach(function (list) {
    var video = document.querySelector('video[data-chapters-for="' + list.dataset.video + '"]');
    if (!video) return;
    list.addEventListener("click", function (ev) {
      var a = ev.target.closest("a[data-start]");
      if (!a) return;
      ev.preventDefault();
      video.currentTime = parseFloat(a.dataset.start);
      video.play().catch(function () {});
    });
  });
})();

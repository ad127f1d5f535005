// The page: send a photo to POST /v1/localize, draw the answer. No build step, no libraries.
"use strict";

const $ = (id) => document.getElementById(id);
const token = $("token");
token.value = sessionStorage.getItem("textinplace-token") || "";
token.addEventListener("change", () => sessionStorage.setItem("textinplace-token", token.value));
let frame = 0;

function headers() {
  return token.value ? { Authorization: "Bearer " + token.value } : {};
}

async function call(url, options) {
  const response = await fetch(url, { ...options, headers: headers() });
  if (!response.ok) {
    let detail = response.statusText;
    try { detail = (await response.json()).detail; } catch (e) { /* not JSON */ }
    throw new Error(response.status + ": " + (typeof detail === "string" ? detail : JSON.stringify(detail)));
  }
  return response;
}

function drawBoxes(context, boxes, scale, colour) {
  context.strokeStyle = colour;
  context.lineWidth = 2;
  context.font = "14px sans-serif";
  context.fillStyle = colour;
  for (const box of boxes) {
    context.beginPath();
    box.quad.forEach(([x, y], i) => (i ? context.lineTo(x * scale, y * scale) : context.moveTo(x * scale, y * scale)));
    context.closePath();
    context.stroke();
    context.fillText(box.text, box.quad[0][0] * scale, box.quad[0][1] * scale - 3);
  }
}

function drawImage(canvas, bitmap, maxWidth) {
  const scale = Math.min(1, maxWidth / bitmap.width);
  canvas.width = Math.round(bitmap.width * scale);
  canvas.height = Math.round(bitmap.height * scale);
  const context = canvas.getContext("2d");
  context.drawImage(bitmap, 0, 0, canvas.width, canvas.height);
  return { context, scale };
}

async function showCandidate(candidate) {
  const figure = document.createElement("figure");
  figure.className = "candidate";
  const canvas = document.createElement("canvas");
  const caption = document.createElement("figcaption");
  caption.textContent = `#${candidate.rank + 1} floor ${candidate.floor} (${candidate.x.toFixed(1)}, ` +
    `${candidate.y.toFixed(1)}) text ${candidate.text_score.toFixed(2)} ` +
    `${candidate.matched_texts.join(", ")} — ${candidate.key}`;
  figure.append(canvas, caption);
  $("candidates").append(figure);
  const path = candidate.key.split("/").map(encodeURIComponent).join("/");
  const response = await call("/v1/thumbnails/" + path);
  const thumbScale = parseFloat(response.headers.get("X-Scale") || "1");
  const bitmap = await createImageBitmap(await response.blob());
  const { context, scale } = drawImage(canvas, bitmap, 320);
  drawBoxes(context, candidate.matched_boxes, thumbScale * scale, "#e30");
}

function showHistory(answer) {
  frame += 1;
  const row = document.createElement("tr");
  const posterior = Object.entries(answer.floor_posterior)
    .sort((a, b) => Number(a[0]) - Number(b[0]))
    .map(([floor, p]) => `${floor}: <span class="bar" style="width:${Math.round(p * 80)}px"></span> ${p.toFixed(2)}`)
    .join(" ");
  row.innerHTML = `<td>${frame}</td><td>${answer.floor ?? "-"}</td><td>${answer.confidence.toFixed(2)}</td>` +
    `<td>${posterior}</td>`;
  $("history").tBodies[0].prepend(row);
}

async function localize(file) {
  $("error").textContent = "";
  $("summary").textContent = "localising…";
  $("candidates").replaceChildren();
  const params = new URLSearchParams({ top: $("top").value || "5" });
  if ($("stream").value) {  // each photo the stream's next frame (no timestamp: one frame interval on)
    params.set("stream", $("stream").value);
    if ($("height").value) params.set("height", $("height").value);  // where the camera is: a ride moves the floor
  }
  const form = new FormData();
  form.append("image", file);
  try {
    const answer = await (await call("/v1/localize?" + params, { method: "POST", body: form })).json();
    const seconds = Object.values(answer.seconds).reduce((a, b) => a + b, 0);
    $("summary").innerHTML = `<span id="floor">floor ${answer.floor ?? "unknown"}</span>, ` +
      `confidence <span id="confidence">${answer.confidence.toFixed(2)}</span> (${seconds.toFixed(2)} s)`;
    const bitmap = await createImageBitmap(file);
    const { context, scale } = drawImage($("query"), bitmap, 480);
    drawBoxes(context, answer.text_boxes, scale, "#0a0");
    $("query-texts").textContent = "texts read: " + (answer.text_boxes.map((b) => b.text).join(", ") || "none");
    showHistory(answer);
    for (const candidate of answer.candidates) await showCandidate(candidate);
  } catch (error) {
    $("summary").textContent = "";
    $("error").textContent = error.message;
  }
}

$("file").addEventListener("change", (event) => event.target.files[0] && localize(event.target.files[0]));
const drop = $("drop");
drop.addEventListener("dragover", (event) => { event.preventDefault(); drop.classList.add("over"); });
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", (event) => {
  event.preventDefault();
  drop.classList.remove("over");
  if (event.dataTransfer.files[0]) localize(event.dataTransfer.files[0]);
});
$("reset").addEventListener("click", async () => {
  if (!$("stream").value) return;
  try {
    await call("/v1/streams/" + encodeURIComponent($("stream").value), { method: "DELETE" });
    $("history").tBodies[0].replaceChildren();
    frame = 0;
  } catch (error) {
    $("error").textContent = error.message;
  }
});

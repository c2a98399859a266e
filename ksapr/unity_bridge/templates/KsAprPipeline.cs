// ksapr — the KS-APR pipeline of the Python reference (ksapr.runtime.selector), rule for rule, on
// OpenCV for Unity 3.x; Unity-free, so the very same file runs under mono in ksapr's simulator.
// Every parameter comes from the bundle: d_th / gamma / ratio, the feature resize / crop and the SIFT
// parameters from database.ksdb, the model's input size, resize rule and colour order from
// manifest.json.  Stages and reason strings are the Python runtime's.
using System;
using System.Collections.Generic;
using System.Diagnostics;
using System.Globalization;
using OpenCVForUnity.CoreModule;
using OpenCVForUnity.Features2dModule;
using OpenCVForUnity.ImgcodecsModule;
using OpenCVForUnity.ImgprocModule;

namespace KsApr
{
    /// Minimal JSON reader (objects, arrays, strings, numbers, true/false/null) for manifest.json and the
    /// .ksdb's feature_params_json; no Unity dependency.
    public static class KsAprJson
    {
        public static object Parse(string s) { int i = 0; object v = Value(s, ref i); Ws(s, ref i); if (i != s.Length) throw new FormatException("trailing JSON"); return v; }
        static void Ws(string s, ref int i) { while (i < s.Length && char.IsWhiteSpace(s[i])) i++; }
        static object Value(string s, ref int i)
        {
            Ws(s, ref i);
            if (i >= s.Length) throw new FormatException("unexpected end of JSON");
            char c = s[i];
            if (c == '{')
            {
                var o = new Dictionary<string, object>(); i++; Ws(s, ref i);
                if (s[i] == '}') { i++; return o; }
                while (true)
                {
                    Ws(s, ref i); string k = (string)Value(s, ref i); Ws(s, ref i);
                    if (s[i++] != ':') throw new FormatException("expected ':'");
                    o[k] = Value(s, ref i); Ws(s, ref i);
                    if (s[i] == ',') { i++; continue; }
                    if (s[i++] == '}') return o;
                    throw new FormatException("expected ',' or '}'");
                }
            }
            if (c == '[')
            {
                var a = new List<object>(); i++; Ws(s, ref i);
                if (s[i] == ']') { i++; return a; }
                while (true)
                {
                    a.Add(Value(s, ref i)); Ws(s, ref i);
                    if (s[i] == ',') { i++; continue; }
                    if (s[i++] == ']') return a;
                    throw new FormatException("expected ',' or ']'");
                }
            }
            if (c == '"')
            {
                var sb = new System.Text.StringBuilder(); i++;
                while (s[i] != '"')
                {
                    if (s[i] == '\\')
                    {
                        i++;
                        char e = s[i++];
                        if (e == 'u') { sb.Append((char)Convert.ToInt32(s.Substring(i, 4), 16)); i += 4; }
                        else sb.Append(e == 'n' ? '\n' : e == 't' ? '\t' : e == 'r' ? '\r' : e == 'b' ? '\b' : e == 'f' ? '\f' : e);
                    }
                    else sb.Append(s[i++]);
                }
                i++;
                return sb.ToString();
            }
            if (s.Substring(i).StartsWith("true")) { i += 4; return true; }
            if (s.Substring(i).StartsWith("false")) { i += 5; return false; }
            if (s.Substring(i).StartsWith("null")) { i += 4; return null; }
            int j = i;
            while (j < s.Length && "+-0123456789.eE".IndexOf(s[j]) >= 0) j++;
            double d = double.Parse(s.Substring(i, j - i), CultureInfo.InvariantCulture);
            i = j;
            return d;
        }
        public static Dictionary<string, object> Obj(object o, string what)
        {
            var d = o as Dictionary<string, object>;
            if (d == null) throw new FormatException(what + " must be a JSON object");
            return d;
        }
    }

    /// Everything the pipeline needs, read from the bundle (never a template constant).
    public sealed class KsAprConfig
    {
        public double DTh, Ratio; public int Gamma;
        public int FeatResize, FeatCrop, MaxFeatures = 0, OctaveLayers = 3;
        public double ContrastThreshold = 0.04, EdgeThreshold = 10.0, Sigma = 1.6;
        public int InputH, InputW, ShortSide; public string Rule, ColorOrder = "RGB", InputName = "image", OutputName = "pose";

        public static KsAprConfig FromBundle(KsAprDatabase db, string manifestJson)
        {
            var c = new KsAprConfig { DTh = db.DTh, Gamma = db.Gamma, Ratio = db.Ratio, FeatResize = db.Resize, FeatCrop = db.Crop };
            if (db.FeatureParamsJson.Length > 0)
            {
                var p = KsAprJson.Obj(KsAprJson.Parse(db.FeatureParamsJson), "feature_params_json");
                if (p.ContainsKey("max_features")) c.MaxFeatures = (int)(double)p["max_features"];
                if (p.ContainsKey("n_octave_layers")) c.OctaveLayers = (int)(double)p["n_octave_layers"];
                if (p.ContainsKey("contrast_threshold")) c.ContrastThreshold = (double)p["contrast_threshold"];
                if (p.ContainsKey("edge_threshold")) c.EdgeThreshold = (double)p["edge_threshold"];
                if (p.ContainsKey("sigma")) c.Sigma = (double)p["sigma"];
            }
            var man = KsAprJson.Obj(KsAprJson.Parse(manifestJson), "manifest.json");
            var model = KsAprJson.Obj(man["model"], "manifest model");
            var pre = KsAprJson.Obj(model["preprocess"], "manifest model.preprocess");
            var size = (List<object>)pre["size"];
            c.InputH = (int)(double)size[0]; c.InputW = (int)(double)size[1];
            c.Rule = (string)pre["rule"];
            c.ShortSide = pre.ContainsKey("short_side") ? (int)(double)pre["short_side"] : 0;
            if (model.ContainsKey("color_order")) c.ColorOrder = (string)model["color_order"];
            if (model.ContainsKey("input_name")) c.InputName = (string)model["input_name"];
            if (c.Rule != "resize" && c.Rule != "resize_short_center_crop") throw new FormatException("unknown preprocessing rule " + c.Rule);
            return c;
        }
    }

    /// One frame's outcome, as ksapr.runtime.FrameResult: reason is keyframe | no_candidate |
    /// few_matches | invalid_pose | bad_image | bad_database; Ms holds per-stage milliseconds.
    public sealed class FrameResult
    {
        public string Name, Reason = "no_candidate", Error; public bool Keyframe; public int Matches = -1, DbIndex = -1;
        public double[] T, Q; public readonly Dictionary<string, double> Ms = new Dictionary<string, double>();
    }

    /// The pipeline.  Mode "paper": SIFT on the query and on the retrieved stored image, BFMatcher
    /// knnMatch(k=2) + ratio test.  Mode "fast": the query SIFT can run while the APR runs (it does not
    /// depend on the pose; see KsAprLocalizer), the stored descriptors come from the .ksdb, no second SIFT.
    /// Thread safety: OpenCV for Unity Mats are not shared between threads here; the query SIFT uses its
    /// own SIFT instance (QuerySift), the stored side another, so one frame's two branches never share one.
    public sealed class KsAprPipeline : IDisposable
    {
        public readonly KsAprDatabase Db; public readonly KsAprConfig Cfg; public readonly string Mode;
        readonly SIFT querySift, dbSift;
        readonly DescriptorMatcher matcher;
        readonly Dictionary<int, Mat> dbDescCache = new Dictionary<int, Mat>();

        public KsAprPipeline(KsAprDatabase db, KsAprConfig cfg, string mode)
        {
            if (mode != "paper" && mode != "fast") throw new ArgumentException("mode must be paper or fast");
            Db = db; Cfg = cfg; Mode = mode;
            querySift = SIFT.create(cfg.MaxFeatures, cfg.OctaveLayers, cfg.ContrastThreshold, cfg.EdgeThreshold, cfg.Sigma);
            dbSift = SIFT.create(cfg.MaxFeatures, cfg.OctaveLayers, cfg.ContrastThreshold, cfg.EdgeThreshold, cfg.Sigma);
            matcher = DescriptorMatcher.create(DescriptorMatcher.BRUTEFORCE);  // NORM_L2, as cv2.BFMatcher(NORM_L2)
        }

        public static double Ms(Stopwatch w) { return w.Elapsed.TotalMilliseconds; }

        /// The APR input: uint8 colour frame (BGR, or RGB with isRgb) → float CHW in [0, 1] in the model's
        /// colour order, by ksapr.runtime.apr.PreprocessRule.apply: "resize" = resize to (H, W), INTER_AREA
        /// when shrinking both sides, else INTER_LINEAR; "resize_short_center_crop" = scale the short side to
        /// ShortSide (each side at least the crop), INTER_AREA when shrinking, crop offsets rounded half to even.
        public float[] AprInput(Mat color, bool isRgb)
        {
            if (color.channels() != 3)  // gray → 3 channels, 4 channels → drop alpha (as PreprocessRule.apply)
            {
                var c3 = new Mat();
                Imgproc.cvtColor(color, c3, color.channels() == 1 ? Imgproc.COLOR_GRAY2BGR : (isRgb ? Imgproc.COLOR_RGBA2RGB : Imgproc.COLOR_BGRA2BGR));
                try { return AprInput(c3, isRgb); } finally { c3.Dispose(); }
            }
            int h = color.rows(), w = color.cols(), th = Cfg.InputH, tw = Cfg.InputW;
            var img = new Mat();
            if (Cfg.Rule == "resize")
            {
                int interp = (tw < w && th < h) ? Imgproc.INTER_AREA : Imgproc.INTER_LINEAR;
                Imgproc.resize(color, img, new Size(tw, th), 0, 0, interp);
            }
            else
            {
                double s = (double)Cfg.ShortSide / Math.Min(h, w);
                int nw = Math.Max(tw, (int)Math.Round(w * s, MidpointRounding.ToEven)), nh = Math.Max(th, (int)Math.Round(h * s, MidpointRounding.ToEven));
                var scaled = new Mat();
                Imgproc.resize(color, scaled, new Size(nw, nh), 0, 0, s < 1 ? Imgproc.INTER_AREA : Imgproc.INTER_LINEAR);
                int y0 = (int)Math.Round((nh - th) / 2.0, MidpointRounding.ToEven), x0 = (int)Math.Round((nw - tw) / 2.0, MidpointRounding.ToEven);
                using (var roi = new Mat(scaled, new Rect(x0, y0, tw, th))) img = roi.clone();
                scaled.Dispose();
            }
            var px = new byte[th * tw * 3];
            img.get(0, 0, px);
            img.Dispose();
            bool swap = isRgb != (Cfg.ColorOrder == "RGB");  // the frame's order vs the model's
            var chw = new float[3 * th * tw];
            int plane = th * tw;
            for (int i = 0; i < plane; i++)
                for (int c = 0; c < 3; c++)
                    chw[c * plane + i] = px[3 * i + (swap ? 2 - c : c)] * (1f / 255f);
            return chw;
        }

        /// The feature image, as ksapr.runtime.features.preprocess: gray, resize FeatResize² (INTER_AREA),
        /// centre-crop FeatCrop² at offset floor((resize − crop) / 2).
        public Mat FeatureImage(Mat color, bool isRgb)
        {
            var gray = new Mat(); var small = new Mat();
            int code = color.channels() == 1 ? -1 : color.channels() == 4 ? (isRgb ? Imgproc.COLOR_RGBA2GRAY : Imgproc.COLOR_BGRA2GRAY)
                : (isRgb ? Imgproc.COLOR_RGB2GRAY : Imgproc.COLOR_BGR2GRAY);
            if (code < 0) gray = color.clone(); else Imgproc.cvtColor(color, gray, code);
            Imgproc.resize(gray, small, new Size(Cfg.FeatResize, Cfg.FeatResize), 0, 0, Imgproc.INTER_AREA);
            int o = (Cfg.FeatResize - Cfg.FeatCrop) / 2;
            Mat crop;
            using (var roi = new Mat(small, new Rect(o, o, Cfg.FeatCrop, Cfg.FeatCrop))) crop = roi.clone();
            gray.Dispose(); small.Dispose();
            return crop;
        }

        /// SIFT descriptors (CV_32F) of a feature image; thread: the caller's (one SIFT per branch).
        public Mat QueryDescriptors(Mat featureImage)
        {
            var kp = new MatOfKeyPoint(); var d = new Mat();
            querySift.detectAndCompute(featureImage, new Mat(), kp, d);
            kp.Dispose();
            return d;
        }

        /// The retrieved image's descriptors: paper — SIFT on the decoded stored image; fast — the .ksdb's.
        public Mat DbDescriptors(int j)
        {
            if (Mode == "fast" && Db.HasFeatures)
            {
                if (dbDescCache.TryGetValue(j, out Mat cached)) return cached;
                int k = Db.KeypointCount(j);
                var u8 = new Mat(k, Db.DescriptorDim, CvType.CV_8UC1);
                if (k > 0) u8.put(0, 0, Db.Descriptors(j));
                var f = new Mat();
                u8.convertTo(f, CvType.CV_32F);
                u8.Dispose();
                if (dbDescCache.Count > 64) { foreach (var m in dbDescCache.Values) m.Dispose(); dbDescCache.Clear(); }
                dbDescCache[j] = f;
                return f;
            }
            Mat stored;
            using (var buf = new MatOfByte(Db.ImageBytes(j))) stored = Imgcodecs.imdecode(buf, Imgcodecs.IMREAD_GRAYSCALE);
            var kp = new MatOfKeyPoint(); var d = new Mat();
            dbSift.detectAndCompute(stored, new Mat(), kp, d);
            stored.Dispose(); kp.Dispose();
            return d;
        }

        /// Lowe's ratio test over knnMatch(k=2), as ksapr.runtime.matching.BFMatcher.
        public int GoodMatches(Mat q, Mat t)
        {
            if (q.rows() == 0 || t.rows() < 2) return 0;
            var knn = new List<MatOfDMatch>();
            matcher.knnMatch(q, t, knn, 2);
            int good = 0;
            foreach (MatOfDMatch m in knn)
            {
                DMatch[] p = m.toArray();
                if (p.Length == 2 && p[0].distance < Cfg.Ratio * p[1].distance) good++;
            }
            return good;
        }

        /// Retrieval → query features (``speculative``: the worker thread's, awaited only when there is a
        /// candidate; else computed now from ``featureImage``) → stored features → match → decision.
        /// Never throws: a database failure is reason "bad_database", anything else "bad_image".
        public FrameResult Verify(string name, double[] pose, Func<Mat> featureImage, Func<Mat> speculative, FrameResult r = null)
        {
            r = r ?? new FrameResult { Name = name };
            var w = Stopwatch.StartNew();
            try
            {
                double n = pose == null || pose.Length != 7 ? 0 : Math.Sqrt(pose[3] * pose[3] + pose[4] * pose[4] + pose[5] * pose[5] + pose[6] * pose[6]);
                bool finite = pose != null && Array.TrueForAll(pose, v => !double.IsNaN(v) && !double.IsInfinity(v));
                if (!finite || !(n >= 1e-12)) { r.Reason = "invalid_pose"; r.Error = "APR output is not a valid pose"; return r; }
                r.T = new[] { pose[0], pose[1], pose[2] };
                r.Q = new[] { pose[3] / n, pose[4] / n, pose[5] / n, pose[6] / n };
                w.Restart();
                int j = KsAprRetrieval.Retrieve(Db.Positions, Db.Rotations, r.T, r.Q, Cfg.DTh);
                Set(r, "retrieve", Ms(w));
                if (j < 0) { r.Reason = "no_candidate"; return r; }
                r.DbIndex = j;
                Mat queryDesc = null;
                if (speculative != null)
                {
                    w.Restart();
                    queryDesc = speculative();
                    Set(r, "query_wait", Ms(w));  // what the verification waited for the worker thread's SIFT
                }
                else  // the sequential path: features only for frames with a candidate
                {
                    w.Restart();
                    Mat fi = featureImage();
                    Set(r, "feature_preprocess", Ms(w));
                    w.Restart();
                    queryDesc = QueryDescriptors(fi);
                    Set(r, "query_features", Ms(w));
                    fi.Dispose();
                }
                w.Restart();
                Mat dbDesc = DbDescriptors(j);
                Set(r, "db_features", Ms(w));
                w.Restart();
                r.Matches = GoodMatches(queryDesc, dbDesc);
                Set(r, "match", Ms(w));
                if (Mode == "paper") dbDesc.Dispose();
                queryDesc.Dispose();
                r.Keyframe = r.Matches >= Cfg.Gamma;
                r.Reason = r.Keyframe ? "keyframe" : "few_matches";
            }
            catch (KsAprFormatException e) { r.Keyframe = false; r.Reason = "bad_database"; r.Error = e.Kind + ": " + e.Message; }
            catch (Exception e) { r.Keyframe = false; r.Reason = "bad_image"; r.Error = e.GetType().Name + ": " + e.Message; }
            return r;
        }

        /// Stage timings may be written by the SIFT worker thread too: every write takes the result's lock.
        static void Set(FrameResult r, string stage, double ms) { lock (r) r.Ms[stage] = ms; }

        public void Dispose()
        {
            foreach (var m in dbDescCache.Values) m.Dispose();
            dbDescCache.Clear();
            querySift.Dispose(); dbSift.Dispose(); matcher.Dispose();
        }
    }
}

// Test driver: the OpenCV for Unity shim behaves as the vendor's classes do (type checks, native
// MatOfDMatch rows, 7-channel MatOfKeyPoint, ObjectDisposedException, Texture2DToMat's flip) and its
// live-Mat probe counts every native Mat.  Prints "ok" last, or throws.
using System;
using System.Collections.Generic;
using OpenCVForUnity.CoreModule;
#if KSAPR_OPENCVFORUNITY_3_0_4_OR_NEWER
using OpenCVForUnity.FeaturesModule;
using MatUtils = OpenCVForUnity.UnityIntegration.OpenCVMatUnityUtils;
#else
using OpenCVForUnity.Features2dModule;
using MatUtils = OpenCVForUnity.UnityIntegration.OpenCVMatUtils;
#endif
using UnityEngine;

static class ShimCheck
{
    static void Expect<T>(Action a, string what) where T : Exception
    {
        try { a(); } catch (T) { return; }
        throw new Exception("expected " + typeof(T).Name + ": " + what);
    }
    static void Check(bool c, string what) { if (!c) throw new Exception("failed: " + what); }

    static void Leak() { new Mat(1, 1, CvType.CV_8UC1); }  // never disposed: the GC's finalizer frees it

    static int Main()
    {
        long base0 = SimProbe.LiveMats;
        using (var f = new Mat(2, 2, CvType.CV_32FC1))
        {
            Expect<CvException>(() => f.get(0, 0, new byte[4]), "byte[] from a CV_32F Mat");
            Expect<CvException>(() => f.put(0, 0, new byte[4]), "byte[] into a CV_32F Mat");
            using (var u = new Mat(2, 2, CvType.CV_8UC3)) Expect<CvException>(() => u.get(0, 0, new byte[4]), "not a multiple of the channels");
            using (var u = new Mat(2, 2, CvType.CV_8UC1)) Expect<CvException>(() => u.get(0, 0, new float[4]), "float[] from a CV_8U Mat");
        }
        var gone = new Mat(1, 1, CvType.CV_8UC1);
        gone.Dispose();
        Expect<ObjectDisposedException>(() => gone.rows(), "a disposed Mat");

        // SIFT + knnMatch on a textured image: keypoints N×1 CV_32FC(7); matches native N×1 CV_32FC4 rows.
        using (var img = new Mat(200, 200, CvType.CV_8UC1))
        using (var kp = new MatOfKeyPoint())
        using (var d = new Mat())
        using (var mask = new Mat())
        using (var sift = SIFT.create())
        using (var matcher = DescriptorMatcher.create(DescriptorMatcher.BRUTEFORCE))
        {
            var px = new byte[200 * 200];
            var rng = new System.Random(1);
            for (int i = 0; i < px.Length; i++) px[i] = (byte)(((i / 200) / 10 + (i % 200) / 10) % 2 == 0 ? rng.Next(0, 80) : rng.Next(160, 255));
            img.put(0, 0, px);
            Expect<ArgumentNullException>(() => sift.detectAndCompute(img, null, kp, d), "a null mask (the vendor dereferences it)");
            sift.detectAndCompute(img, mask, kp, d);
            Check(kp.rows() > 10 && kp.cols() == 1 && kp.type() == CvType.CV_32FC(7), "MatOfKeyPoint N×1 CV_32FC7, got " + kp.rows() + "×" + kp.cols() + " type " + kp.type());
            Check(kp.toArray().Length == kp.rows(), "toArray length");
            var rows = new List<MatOfDMatch>();
            long before = SimProbe.LiveMats;
            matcher.knnMatch(d, d, rows, 2);
            Check(rows.Count == d.rows() && SimProbe.LiveMats == before + rows.Count, "one native Mat per query row");
            foreach (var m in rows)
            {
                Check(m.rows() == 2 && m.cols() == 1 && m.type() == CvType.CV_32FC4, "MatOfDMatch 2×1 CV_32FC4");
                DMatch[] p = m.toArray();
                Check(p.Length == 2 && p[0].distance <= p[1].distance && p[0].distance == 0, "self-match first");
                m.Dispose();
            }
            Check(SimProbe.LiveMats == before, "rows freed");
        }

        // Texture2DToMat: Unity's bottom-up rows → a top-down Mat (the vendor's default flip); size checked;
        // a texture that is not readable throws UnityException.
        var tex = new Texture2D(3, 2, TextureFormat.RGBA32);
        var raw = new byte[3 * 2 * 4];
        for (int i = 0; i < raw.Length; i++) raw[i] = (byte)i;
        tex.LoadRawTextureData(raw);
        using (var m = new Mat(2, 3, CvType.CV_8UC4))
        {
            MatUtils.Texture2DToMat(tex, m);
            var top = new byte[12];
            m.get(0, 0, top);
            Check(top[0] == 12, "row 0 of the Mat is the texture's last (top) row");
            using (var wrong = new Mat(3, 3, CvType.CV_8UC4))
                Expect<ArgumentException>(() => MatUtils.Texture2DToMat(tex, wrong), "size mismatch");
            tex.isReadable = false;
            Expect<UnityException>(() => MatUtils.Texture2DToMat(tex, m), "a texture that is not readable");
        }
        Leak();
        GC.Collect(); GC.WaitForPendingFinalizers();
        Check(SimProbe.LiveMats == base0, "live Mats back to " + base0 + ", got " + SimProbe.LiveMats);
        Check(SimProbe.FinalizedUndisposed >= 1, "a Mat left to the GC is counted as undisposed");
        Console.WriteLine("ok");
        return 0;
    }
}
